"""`nqr-train` from the command line: exit codes and messages a person reads."""

import json

import cv2

from nqr_train.cli import main


def test_sim_writes_a_farm_and_prints_its_summary(tmp_path, capsys):
    out = tmp_path / "farm"
    assert main(["sim", "--preset", "easy", "--growers", "1", "--captures", "1", "--out", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["growers"] == 1 and summary["bench_images"] == 1
    assert (out / "farm.json").is_file()


def test_preview_writes_a_png_contact_sheet(small_farm, tmp_path):
    png = tmp_path / "sheet.png"
    assert main(["sim", "preview", "--data", str(small_farm), "--out", str(png)]) == 0
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > 1000


def test_bad_arguments_and_missing_data_are_clear(tmp_path, capsys, small_farm):
    assert main(["sim", "--growers", "0", "--out", str(tmp_path)]) == 2
    assert "--growers must be at least 1" in capsys.readouterr().err
    assert main(["baseline", "--data", str(tmp_path / "none")]) == 1
    assert "farm.json: file not found" in capsys.readouterr().err
    assert main(["baseline", "--data", str(tmp_path), "--methods", "surf"]) == 2
    adapt = ["adapt", "--data", str(small_farm), "--base", str(tmp_path), "--out", str(tmp_path / "out")]
    assert main([*adapt, "--max-share", "0"]) == 2
    assert "--max-share 0.0: not in (0, 1]" in capsys.readouterr().err
    assert main([*adapt, "--unlabelled", str(tmp_path / "none")]) == 1
    assert str(tmp_path / "none") in capsys.readouterr().err  # the farm named, not --data


def test_set_overrides_a_farm_parameter_and_rejects_unknown_keys(tmp_path, capsys):
    from nqr_train.sim import config

    assert config.parse_overrides(["moisture_persistence=0.5", "grow_k1=[-0.1, -0.05]"]) == {
        "moisture_persistence": 0.5,
        "grow_k1": (-0.1, -0.05),
    }
    assert main(["sim", "--growers", "1", "--out", str(tmp_path), "--set", "no_such=1"]) == 2
    assert "FarmConfig field" in capsys.readouterr().err
