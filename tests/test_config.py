"""Settings: the keys that moved to ``[appearance]`` still load, with a deprecation note."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from torchtrack.config import (
    MOVED_KEYS,
    AppearanceSettings,
    EvidenceSettings,
    TrackerConfig,
    config_from_dict,
    config_to_dict,
    load_config,
    result_settings,
)
from torchtrack.errors import ConfigError

OLD = {"evidence": {"roi_margin_px": 25}, "matching": {"occlusion_tol_m": 0.05, "exact_self_occlusion": True}}


def test_moved_keys_load_from_their_old_tables_with_a_one_line_warning(tmp_path):
    path = tmp_path / "old.toml"
    path.write_text("[evidence]\nroi_margin_px = 25\nk_sigma = 5.0\n\n[matching]\nocclusion_tol_m = 0.05\n"
                    "exact_self_occlusion = true\n")
    with pytest.warns(FutureWarning) as record:
        cfg = load_config(path)
    assert cfg.appearance == AppearanceSettings(roi_margin_px=25, occlusion_tol_m=0.05, exact_self_occlusion=True)
    assert cfg.evidence.k_sigma == 5.0
    notes = [str(w.message) for w in record]
    assert len(notes) == 3 and all("\n" not in n and str(path) in n and "deprecated" in n for n in notes)
    assert any("[evidence] roi_margin_px" in n and "[appearance] roi_margin_px" in n for n in notes)
    # the new table loads without a note
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert config_from_dict({"appearance": {"roi_margin_px": 25}}).appearance.roi_margin_px == 25


def test_every_moved_key_lands_where_it_lives_now():
    for (old_group, key), (new_group, new_key) in MOVED_KEYS.items():
        value = OLD[old_group][key]
        with pytest.warns(FutureWarning, match=rf"\[{old_group}\] {key} is deprecated"):
            cfg = config_from_dict({old_group: {key: value}})
        assert getattr(getattr(cfg, new_group), new_key) == value
        assert key not in config_to_dict(cfg)[old_group]


def test_a_moved_key_given_twice():
    with pytest.warns(FutureWarning):  # the same value in both tables is no conflict
        cfg = config_from_dict({"evidence": {"roi_margin_px": 30}, "appearance": {"roi_margin_px": 30}})
    assert cfg.appearance.roi_margin_px == 30
    with pytest.raises(ConfigError, match=r"\[evidence\] roi_margin_px and \[appearance\] roi_margin_px differ"):
        config_from_dict({"evidence": {"roi_margin_px": 30}, "appearance": {"roi_margin_px": 31}})
    with pytest.raises(ConfigError, match="out of range"):  # an old key is checked like a new one
        with pytest.warns(FutureWarning):
            config_from_dict({"evidence": {"roi_margin_px": -1}})


def test_replace_takes_a_moved_key_too():
    with pytest.warns(FutureWarning):
        cfg = TrackerConfig().replace(evidence={"roi_margin_px": 12})
    assert cfg.appearance.roi_margin_px == 12


def test_the_command_line_prints_the_note(tmp_path):
    path = tmp_path / "old.toml"
    path.write_text("[matching]\nocclusion_tol_m = 0.05\n")
    r = subprocess.run([sys.executable, "-c", f"from torchtrack.config import load_config; load_config({str(path)!r})"],
                       capture_output=True, text=True, cwd=Path(__file__).parents[1], check=True)
    assert "FutureWarning" in r.stderr and "[matching] occlusion_tol_m is deprecated" in r.stderr


def test_a_recorded_config_of_an_earlier_version_compares_as_it_loads():
    """run.json of a run before the move: the moved keys in their old tables, no [appearance], and
    none of the evidence keys added since. Resuming compares its result settings with this run's."""
    now = config_to_dict(TrackerConfig())
    old = {g: dict(t) for g, t in now.items() if g != "appearance"}
    old["evidence"]["roi_margin_px"] = now["appearance"]["roi_margin_px"]
    old["matching"].update(occlusion_tol_m=0.03, exact_self_occlusion=False)
    for key in ("roi_pad_px", "canny_sigma_px", "min_contrast", "include_holes"):
        del old["evidence"][key]
    assert result_settings(old) == result_settings(now)
    old["matching"]["occlusion_tol_m"] = 0.04
    assert result_settings(old) != result_settings(now)


def test_one_settings_class_for_the_evidence():
    """The tracker and extract_evidence read the same class, with the same defaults."""
    import torchtrack.evidence

    assert torchtrack.evidence.EvidenceSettings is EvidenceSettings
    assert TrackerConfig().evidence == EvidenceSettings() and EvidenceSettings().contour_spacing_px == 3.0
    with pytest.raises(ConfigError, match=r"\[evidence\] contour_spacing_px"):
        EvidenceSettings(contour_spacing_px=0.0)
