//! The ONNX contract with `train_py` (DESIGN.md, "The ONNX contract"): graph tensor names
//! and `metadata_props` keys, mirrored from `train_py/monolift_train/names.py`. The
//! integration test `contract_matches_python` compares every constant here with the
//! Python module, so the two cannot drift apart. Code elsewhere in the crate reads names
//! from here or from the model's metadata, never from literals.

pub const RGB: &str = "rgb";
pub const DEPTH_HEATMAP: &str = "depth_heatmap";
pub const INSTRUCTION: &str = "instruction";
/// Metric sensor depth, float32 [B, H, h, w] metres (`--target rgbd-sensor`).
pub const SENSOR_DEPTH: &str = "depth";
/// golden.npz: the reference heatmaps of its `depth` samples (depth.depth_to_heatmap).
pub const GOLDEN_SENSOR_HEATMAP: &str = "depth_heatmap_of_depth";
pub const STUDENT_ACTION_MEAN: &str = "student_action_mean";
pub const STUDENT_ACTION_STD: &str = "student_action_std";
pub const TEACHER_ACTION_MEAN: &str = "teacher_action_mean";
pub const TEACHER_ACTION_STD: &str = "teacher_action_std";
pub const ENCODER_BOUNDARY: &str = "student_spatial_tokens";

pub const META_FORMAT: &str = "monolift.format";
pub const META_VARIANT: &str = "monolift.variant";
pub const META_CONFIG: &str = "monolift.config";
pub const META_CONFIG_HASH: &str = "monolift.config_sha256";
pub const META_HISTORY: &str = "monolift.history";
pub const META_IMAGE_SIZE: &str = "monolift.image_size";
pub const META_ACTION_DIM: &str = "monolift.action_dim";
pub const META_ACTION_MEAN: &str = "monolift.action_mean";
pub const META_ACTION_STD: &str = "monolift.action_std";
pub const META_ACTION_LOW: &str = "monolift.action_low";
pub const META_ACTION_HIGH: &str = "monolift.action_high";
pub const META_ENCODER_BOUNDARY: &str = "monolift.encoder_boundary";
pub const META_TRAIN_STEP: &str = "monolift.train_step";
pub const META_PAD_MODE: &str = "monolift.history_padding";
pub const META_CONTROL_RATE: &str = "monolift.control_rate_hz";
pub const META_INSTRUCTIONS: &str = "monolift.instructions";
/// 256 x [r, g, b]: the depth heatmap colormap (train_py's depth.COLORMAP).
pub const META_HEATMAP_LUT: &str = "monolift.heatmap_lut";
/// JSON [near, far] metres: heatmaps on that fixed range of metric depth (data.heatmap_range);
/// [] or absent: per-frame min-max.
pub const META_HEATMAP_RANGE: &str = "monolift.heatmap_range";
/// On a depth-estimator export: its variant, its weights ("random (seed N)" or a dir), S.
pub const META_DEPTH_VARIANT: &str = "monolift.depth.variant";
pub const META_DEPTH_WEIGHTS: &str = "monolift.depth.weights";
pub const META_DEPTH_INPUT: &str = "monolift.depth.input_size";
/// The PyTorch model's parameter count (the published sizes count this).
pub const META_DEPTH_ARCH_PARAMS: &str = "monolift.depth.architecture_parameters";
/// JSON: an imported dataset's origin (data.attrs["source"] of the training file).
pub const META_DATASET: &str = "monolift.dataset";
/// The contract version this compiler understands (names.FORMAT_VERSION).
pub const FORMAT_VERSION: u32 = 1;

/// (Python name in names.py, Rust value) for the cross-language check.
pub const ALL: &[(&str, &str)] = &[
    ("RGB", RGB),
    ("DEPTH_HEATMAP", DEPTH_HEATMAP),
    ("INSTRUCTION", INSTRUCTION),
    ("SENSOR_DEPTH", SENSOR_DEPTH),
    ("GOLDEN_SENSOR_HEATMAP", GOLDEN_SENSOR_HEATMAP),
    ("STUDENT_ACTION_MEAN", STUDENT_ACTION_MEAN),
    ("STUDENT_ACTION_STD", STUDENT_ACTION_STD),
    ("TEACHER_ACTION_MEAN", TEACHER_ACTION_MEAN),
    ("TEACHER_ACTION_STD", TEACHER_ACTION_STD),
    ("ENCODER_BOUNDARY", ENCODER_BOUNDARY),
    ("META_FORMAT", META_FORMAT),
    ("META_VARIANT", META_VARIANT),
    ("META_CONFIG", META_CONFIG),
    ("META_CONFIG_HASH", META_CONFIG_HASH),
    ("META_HISTORY", META_HISTORY),
    ("META_IMAGE_SIZE", META_IMAGE_SIZE),
    ("META_ACTION_DIM", META_ACTION_DIM),
    ("META_ACTION_MEAN", META_ACTION_MEAN),
    ("META_ACTION_STD", META_ACTION_STD),
    ("META_ACTION_LOW", META_ACTION_LOW),
    ("META_ACTION_HIGH", META_ACTION_HIGH),
    ("META_ENCODER_BOUNDARY", META_ENCODER_BOUNDARY),
    ("META_TRAIN_STEP", META_TRAIN_STEP),
    ("META_PAD_MODE", META_PAD_MODE),
    ("META_CONTROL_RATE", META_CONTROL_RATE),
    ("META_INSTRUCTIONS", META_INSTRUCTIONS),
    ("META_HEATMAP_LUT", META_HEATMAP_LUT),
    ("META_HEATMAP_RANGE", META_HEATMAP_RANGE),
    ("META_DEPTH_VARIANT", META_DEPTH_VARIANT),
    ("META_DEPTH_WEIGHTS", META_DEPTH_WEIGHTS),
    ("META_DEPTH_INPUT", META_DEPTH_INPUT),
    ("META_DEPTH_ARCH_PARAMS", META_DEPTH_ARCH_PARAMS),
    ("META_DATASET", META_DATASET),
];
