import pytest

from monolift_train import config
from monolift_train.config import ConfigError, from_dict

from conftest import REPO, tiny_dict, write_toml


def test_repo_configs_load():
    mt15 = config.load(REPO / "models/metaworld-mt15.toml")
    assert len(mt15.data.tasks) == 15
    assert mt15.model.image_size == 128 and mt15.model.history == 4
    qs = config.load(REPO / "models/quickstart.toml")
    assert qs.data.tasks and qs.model.image_size == 64 and qs.model.history == 3


def test_unknown_key_names_key_and_file(tmp_path):
    d = tiny_dict(tmp_path)
    d["model"]["widht"] = 3
    p = write_toml(tmp_path / "bad.toml", d)
    with pytest.raises(ConfigError) as e:
        config.load(p)
    assert "model.widht" in str(e.value) and str(p) in str(e.value)


def test_unknown_section(tmp_path):
    d = tiny_dict(tmp_path)
    d["optimiser"] = {"lr": 1}
    p = write_toml(tmp_path / "bad.toml", d)
    with pytest.raises(ConfigError, match="unknown key 'optimiser'"):
        config.load(p)


def test_wrong_type_names_field(tmp_path):
    d = tiny_dict(tmp_path)
    d["train"]["steps"] = "many"
    with pytest.raises(ConfigError, match="train.steps must be int"):
        from_dict(d, "x.toml")


def test_history_below_three_with_temporal_is_an_error(tmp_path):
    d = tiny_dict(tmp_path, model={"history": 2})
    with pytest.raises(ConfigError, match="loss.temporal needs model.history >= 3"):
        from_dict(d, "x.toml")
    d["loss"] = {"temporal": False}
    assert from_dict(d, "x.toml").model.history == 2
    d["loss"] = {"variant": "rgb-only"}  # no teacher: no temporal term, H = 2 is fine
    assert from_dict(d, "x.toml").loss.uses_temporal is False


def test_inconsistent_architecture(tmp_path):
    with pytest.raises(ConfigError, match="divisible by model.decoder_heads"):
        from_dict(tiny_dict(tmp_path, model={"decoder_heads": 5}), "x.toml")
    with pytest.raises(ConfigError, match="divisible by the encoder stride"):
        from_dict(tiny_dict(tmp_path, model={"image_size": 20}), "x.toml")


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        config.load(tmp_path / "nope.toml")
    (tmp_path / "broken.toml").write_text("[model\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(tmp_path / "broken.toml")


def test_set_overrides_fields_and_checks_them():
    cfg = config.load(REPO / "models/quickstart.toml")
    x = config.override(cfg, ["loss.variant=rgb-only", "train.seed=3", "train.lr=2e-3", "loss.spatial=false"])
    assert (x.loss.variant, x.train.seed, x.train.lr, x.loss.spatial) == ("rgb-only", 3, 2e-3, False)
    assert x.sha256() != cfg.sha256() and config.override(cfg, []).sha256() == cfg.sha256()
    for bad, msg in [
        ("loss.nope=1", "unknown key 'loss.nope'"),
        ("foo.bar=1", "no config section 'foo'"),
        ("loss.variant=bogus", "loss.variant must be one of"),
        ("x", "SECTION.KEY=VALUE"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            config.override(cfg, [bad])


def test_heatmap_range_is_checked_and_needs_metric_depth():
    cfg = config.load(REPO / "models/quickstart.toml")
    assert cfg.data.heatmap_range == []  # the default: per-frame min-max
    x = config.override(cfg, ["data.heatmap_range=[0.5, 2]"])
    assert x.data.heatmap_range == [0.5, 2] and x.sha256() != cfg.sha256()
    for bad, msg in [
        ("data.heatmap_range=[0.5]", r"must be \[near, far\]"),
        ("data.heatmap_range=[2.0, 0.5]", "0 < near < far"),
        ("data.heatmap_range=[0, 2.0]", "0 < near < far"),
        ("data.heatmap_range=0.5", "must be a list"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            config.override(cfg, [bad])
    with pytest.raises(ConfigError, match="needs metric depth"):
        config.override(cfg, ["data.heatmap_range=[0.5, 2.0]", "data.depth_source=depth-anything-v2:/w"])


def test_every_study_variant_is_a_valid_config():
    from monolift_train.study import STUDIES

    base = config.load(REPO / "models/reduced.toml")
    for name, table in STUDIES.items():
        for variant, sets in table:
            c = config.override(base, sets)  # validates
            assert (c.model.head == "discrete") == variant.startswith("rt1"), (name, variant)
            if variant == "rt1-trikd":
                assert c.loss.uses_spatial and c.loss.uses_temporal and not c.loss.uses_action


def test_depth_quality_study_runs_the_estimators_with_local_weights_and_lists_the_rest(tmp_path):
    from monolift_train.study import depth_quality_table

    (tmp_path / "vitb").mkdir()
    (tmp_path / "vitb/config.json").write_text("{}")
    (tmp_path / "vits").mkdir()  # no config.json: not a checkpoint
    table, skipped = depth_quality_table(tmp_path)
    assert [v for v, _ in table] == ["depth-sim", "depth-vitb"]
    assert table[1][1] == [f"data.depth_source=depth-anything-v2:{(tmp_path / 'vitb').resolve()}"]
    assert set(skipped) == {"depth-vits", "depth-vitl"} and "no local weights at" in skipped["depth-vits"]
    base = config.load(REPO / "models/reduced.toml")
    assert config.override(base, table[1][1]).data.depth_source.endswith("/vitb")
    table, skipped = depth_quality_table(None)
    assert [v for v, _ in table] == ["depth-sim"] and len(skipped) == 3


def test_every_config_in_models_loads():
    names = sorted(p.name for p in (REPO / "models").glob("*.toml"))
    assert {"hard.toml", "hard-pilot.toml", "reduced.toml", "quickstart.toml"} <= set(names)
    for n in names:
        config.load(REPO / "models" / n)  # validates
