"""The virtual microscope's configuration: reference defaults, overrides, and clear errors."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from shared_paths import shared_file

from retroscope.sim.config import SimConfigError, load_sim_config, reference_dict

REPO = Path(__file__).resolve().parents[1]


def _shared_reference() -> Path | None:
    return shared_file("sim-reference.toml")


def _leaves(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _get(model_dump: dict, dotted: str):
    node = model_dump
    for part in dotted.split("."):
        node = node[part]
    return node


def test_packaged_reference_equals_shared_reference():
    shared = _shared_reference()
    if shared is None:
        pytest.skip("shared/sim-reference.toml is not beside this checkout (set RETROSCOPE_SHARED)")
    assert tomllib.loads(shared.read_text()) == reference_dict()
    # byte-for-byte, comments included: the packaged file is a copy, not a paraphrase
    assert shared.read_text() == (REPO / "src/retroscope/sim/reference.toml").read_text()


def test_defaults_are_the_reference_values():
    cfg = load_sim_config(None).model_dump(mode="python")
    for key, value in _leaves(reference_dict()):
        got = _get(cfg, key)
        if isinstance(value, list):
            got = list(got)
        assert got == value, key


def test_a_file_overrides_keys(tmp_path):
    f = tmp_path / "sim.toml"
    f.write_text('seed = 7\n[stage.x]\nbacklash_steps = 0\n[optics.objectives."4x"]\nna = 0.12\n')
    cfg = load_sim_config(f)
    assert cfg.seed == 7 and cfg.stage.x.backlash_steps == 0
    assert cfg.optics.objectives["4x"].na == 0.12
    assert cfg.optics.objectives["4x"].um_per_px == 2.0  # untouched keys keep the reference value
    assert cfg.stage.y.backlash_steps == 83


@pytest.mark.parametrize("text, names", [
    ("[stage.x]\nbacklash_stepz = 3\n", ["stage.x.backlash_stepz", "unknown key"]),
    ("[stage.y]\num_per_step = -3.1\n", ["stage.y.um_per_step", "greater than 0", "-3.1"]),
    ('[specimen]\nkind = "cells"\n', ["specimen.kind", "tissue", "micrometer", "grid", "image"]),
    ('[specimen]\nkind = "image"\nimage_path = "/nonexistent/slide.png"\n', ["image_path", "/nonexistent/slide.png"]),
    ("[camera]\njpeg_quality = 101\n", ["camera.jpeg_quality", "100"]),
])
def test_bad_config_names_the_key_and_what_is_allowed(tmp_path, text, names):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(SimConfigError) as err:
        load_sim_config(f)
    for n in names:
        assert n in str(err.value)


def test_every_bad_key_is_named_at_once(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[stage.x]\num_per_step = 0\n[camera]\nfps = -1\nwhatever = 1\n")
    msg = str(pytest.raises(SimConfigError, load_sim_config, f).value)
    assert "stage.x.um_per_step" in msg and "camera.fps" in msg and "camera.whatever" in msg


def test_not_toml_and_missing_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("seed = = 1\n")
    assert "not valid TOML" in str(pytest.raises(SimConfigError, load_sim_config, f).value)
    assert "not found" in str(pytest.raises(SimConfigError, load_sim_config, tmp_path / "nope.toml").value)


def test_dof_rule():
    cfg = load_sim_config(None)
    assert cfg.dof_um("4x") == pytest.approx(55.0)
    assert cfg.dof_um("40x") == pytest.approx(0.55 / 0.65 ** 2)
