"""Every name that crosses a boundary, defined once.

Graph tensor names, ONNX ``metadata_props`` keys and dataset keys live here and nowhere
else in the Python package. The Rust crates read the same names from the model's
metadata or the artifact manifest; ``python -m monolift_train names --json`` prints this
module so a cross-language test can compare the two sides.
"""

from __future__ import annotations

# --- graph inputs (DESIGN.md, "The ONNX contract") -------------------------------------
RGB = "rgb"  # uint8 [B, H, h, w, 3]; normalisation happens inside the graph
DEPTH_HEATMAP = "depth_heatmap"  # uint8 [B, H, h, w, 3], pseudo-coloured inverse depth
INSTRUCTION = "instruction"  # float32 [B, 384], MiniLM-L6 sentence embedding
# The RGB+Depth baseline with depth from a sensor (``--target rgbd-sensor``): metric depth,
# float32 [B, H, h, w] metres, made into the heatmap inside the compiled graph. Not an
# input of the joint export; golden.npz carries samples of it and their reference heatmaps.
SENSOR_DEPTH = "depth"
GOLDEN_SENSOR_HEATMAP = "depth_heatmap_of_depth"  # uint8 [B, H, h, w, 3] = depth.depth_to_heatmap(depth)

# --- graph outputs --------------------------------------------------------------------
STUDENT_ACTION_MEAN = "student_action_mean"  # float32 [B, A], normalised action space
STUDENT_ACTION_STD = "student_action_std"  # float32 [B, A], > 0
TEACHER_ACTION_MEAN = "teacher_action_mean"
TEACHER_ACTION_STD = "teacher_action_std"
# The encoder boundary: per-frame spatial tokens of the student, frame-major
# [B*H, N, D] (row b*H + t is frame t of sample b). Everything upstream of it depends
# on one frame only, so the compiler can cut here for streaming.
ENCODER_BOUNDARY = "student_spatial_tokens"

STUDENT_OUTPUTS = (STUDENT_ACTION_MEAN, STUDENT_ACTION_STD)
TEACHER_OUTPUTS = (TEACHER_ACTION_MEAN, TEACHER_ACTION_STD)

# --- ONNX metadata_props keys ---------------------------------------------------------
META_FORMAT = "monolift.format"  # integer format version of this contract
META_VARIANT = "monolift.variant"  # trikd | rgb-only | rgbd
META_CONFIG = "monolift.config"  # the full config as JSON
META_CONFIG_HASH = "monolift.config_sha256"
META_HISTORY = "monolift.history"  # H
META_IMAGE_SIZE = "monolift.image_size"  # "h,w"
META_ACTION_DIM = "monolift.action_dim"
META_ACTION_MEAN = "monolift.action_mean"  # JSON list: un-normalise with a = x*std + mean
META_ACTION_STD = "monolift.action_std"
META_ACTION_LOW = "monolift.action_low"  # JSON list: clamp bounds in the env's units
META_ACTION_HIGH = "monolift.action_high"
META_ENCODER_BOUNDARY = "monolift.encoder_boundary"
META_BOUNDARY_LAYOUT = "monolift.encoder_boundary_layout"
META_TRAIN_STEP = "monolift.train_step"
META_INPUTS = "monolift.inputs"  # JSON list of graph input names, in order
META_OUTPUTS = "monolift.outputs"  # JSON list of graph output names, in order
META_PAD_MODE = "monolift.history_padding"  # how the first H-1 steps are filled
META_CONTROL_RATE = "monolift.control_rate_hz"
META_INSTRUCTIONS = "monolift.instructions"  # JSON {instruction: [384 floats]}
META_HEATMAP_LUT = "monolift.heatmap_lut"  # JSON [[r, g, b] x 256]: depth.COLORMAP, for graph-side heatmaps
META_HEATMAP_RANGE = "monolift.heatmap_range"  # JSON [near, far] metres (data.heatmap_range), [] = per-frame min-max
# On a depth-estimator export (``export-depth``), copied into an rgbd artifact's manifest:
META_DEPTH_VARIANT = "monolift.depth.variant"  # vits | vitb | vitl | "" (from a weights dir)
META_DEPTH_WEIGHTS = "monolift.depth.weights"  # "random (seed N)" or the local weights dir
META_DEPTH_INPUT = "monolift.depth.input_size"  # square input side S
# The PyTorch model's parameter count (what the published sizes count); the graph holds a
# few fewer: parameters inference never reads (DINOv2's mask token, one unused convolution
# of the first fusion stage) are not exported.
META_DEPTH_ARCH_PARAMS = "monolift.depth.architecture_parameters"
# JSON: an imported dataset's origin (data.attrs["source"]: name, version, fps, camera key) -> manifest.dataset
META_DATASET = "monolift.dataset"
FORMAT_VERSION = 1

# History padding: before H frames exist, the window is filled by repeating the
# episode's first frame (training builds windows the same way).
PAD_REPEAT_FIRST = "repeat-first"

# --- dataset (robomimic / LIBERO layout) ----------------------------------------------
DS_DATA = "data"
DS_DEMO_PREFIX = "demo_"
DS_OBS = "obs"
DS_ACTIONS = "actions"
DS_PROPRIO = "proprio"  # inside obs/
DS_OBJECT_POS = "object_pos"  # inside obs/: (T, 3) the task object's position (Meta-World obs[4:7])
DS_HEATMAP_SUFFIX = "_heatmap"  # obs/<camera>_heatmap, written by the depth stage
DS_RGB_SUFFIX = "_rgb"
DS_DEPTH_SUFFIX = "_depth"
DS_ATTR_INSTRUCTION = "language_instruction"
DS_ATTR_TASK = "task"
DS_ATTR_NUM_SAMPLES = "num_samples"
DS_ATTR_FORMAT = "monolift_format"
DS_ATTR_CAMERA = "camera"
DS_ATTR_ACTION_MEAN = "action_mean"
DS_ATTR_ACTION_STD = "action_std"
DS_ATTR_ACTION_LOW = "action_low"
DS_ATTR_ACTION_HIGH = "action_high"
DS_ATTR_SOURCE = "source"  # JSON: where an imported dataset came from (name, version, fps, camera key)


def as_dict() -> dict[str, object]:
    """All public upper-case names of this module, for the cross-language check."""
    return {k: v for k, v in globals().items() if k.isupper()}
