"""Configs: profiles, YAML files, --set overrides, and the errors for bad keys, types and values."""

from __future__ import annotations

import pytest

from posenoise import config as c


def test_profiles_resolve_and_scale():
    smoke, quick, fig8, paper = (c.load_config(p) for p in c.PROFILES)
    assert (smoke.profile, quick.profile, fig8.profile, paper.profile) == ("smoke", "quick", "fig8", "paper")
    # The fig8 profile keeps the paper's geometry: 2 cm cells, 5 m = 250-cell crops.
    assert (fig8.memory.cell_size_m, fig8.fig8.crop_m) == (paper.memory.cell_size_m, 5.0)
    assert c.crop_cells_for(fig8.fig8.crop_m, fig8.memory.cell_size_m, key="k") == paper.memory.crop_cells
    # The paper profile is the dataclass defaults: the papers' sizes.
    assert c.config_to_dict(paper) == c.config_to_dict(c.Config(profile="paper"))
    assert (paper.vo.image_width, paper.vo.image_height, paper.vo.train_pairs_per_action) == (320, 240, 100_000)
    assert (paper.memory.cell_size_m, paper.memory.crop_cells, paper.memory.memory_dim) == (0.02, 250, 256)
    for field in ("train_pairs_per_action", "epochs", "image_width"):
        assert getattr(smoke.vo, field) <= getattr(quick.vo, field) <= getattr(paper.vo, field)
    assert c.profile_path("quick").is_file()


def test_overrides_and_round_trip():
    cfg = c.load_config("smoke", overrides=["vo.epochs=3", "vo.lr=1e-3", "sim.action_spec=pointnav", "seed=7"])
    assert (cfg.vo.epochs, cfg.vo.lr, cfg.sim.action_spec, cfg.seed) == (3, 1e-3, "pointnav", 7)
    assert isinstance(c.load_config("smoke", overrides=["vo.lr=1"]).vo.lr, float)  # int accepted for float
    assert c.config_from_dict(c.config_to_dict(cfg)) == cfg


def test_user_file(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("vo:\n  epochs: 2\nmemory:\n  crop_cells: 64\n")
    cfg = c.load_config("quick", file=path, overrides=["vo.epochs=4"])
    assert (cfg.vo.epochs, cfg.memory.crop_cells, cfg.vo.image_width) == (4, 64, 64)


@pytest.mark.parametrize(
    "override, message",
    [
        ("vo.epoch=3", "unknown config key 'vo.epoch'"),
        ("nosuch.key=1", "unknown config key 'nosuch'"),
        ("vo.epochs=three", "vo.epochs must be of type int"),
        ("vo.epochs=true", "vo.epochs must be of type int"),
        ("vo.epochs=0", "vo.epochs must be > 0"),
        ("sim.hfov_deg=200", "hfov_deg must be < 180"),
        ("sim.action_spec=fast", "action_spec must be 'emqa' or 'pointnav'"),
        ("vo=3", "vo must be a mapping"),
        ("epochs", "expects key=value"),
        ("vo..epochs=3", "expects key=value"),
    ],
)
def test_bad_overrides(override, message):
    with pytest.raises(c.ConfigError, match=message) as info:
        c.load_config("smoke", overrides=[override])
    assert "--" not in str(info.value)  # the CLI names the flag (param "overrides" is --set)


def test_bad_files(tmp_path):
    with pytest.raises(c.ConfigError, match="no such config file"):
        c.load_config("quick", file=tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("vo:\n  epochs: [1,\n")
    with pytest.raises(c.ConfigError, match=r"bad.yaml:\d+: not valid YAML"):
        c.load_config("quick", file=bad)
    bad.write_text("- a list\n")
    with pytest.raises(c.ConfigError, match="mapping"):
        c.load_config("quick", file=bad)
    with pytest.raises(c.ConfigError, match="profile must be one of"):
        c.load_config("huge")
