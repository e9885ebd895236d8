"""The CLI's own commands: synth in both formats, help texts, error exits."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from u2rle import geometry as g
from u2rle.cli import build_parser, main
from u2rle.data import open_dataset


def test_synth_u2rle_format_round_trip(tmp_path):
    assert main(["synth", "--n", "3", "--seed", "2", "--width", "256", "--out", str(tmp_path)]) == 0
    labels = sorted((tmp_path / "label").glob("*.json"))
    assert len(labels) == 3
    ref = open_dataset("synthetic", n=3, seed=2)
    for lab, s in zip(labels, ref, strict=True):
        d = json.loads(lab.read_text())
        np.testing.assert_allclose(np.array(d["polygon_m"]), s.polygon_m)
        assert d["camera_height_m"] == pytest.approx(s.camera_height_m)
        img = cv2.imread(str(tmp_path / "img" / f"{lab.stem}.png"))
        assert img.shape == (128, 256, 3)


def test_synth_horizonnet_format_is_readable(tmp_path):
    assert main(["synth", "--n", "2", "--seed", "1", "--width", "256", "--out", str(tmp_path),
                 "--format", "horizonnet"]) == 0
    ref = open_dataset("synthetic", n=2, seed=1)
    back = open_dataset("horizonnet", tmp_path)  # the format has no scale: 1.6 m assumed
    assert len(back) == 2 and not back.skipped
    for s, b in zip(ref, back, strict=True):
        # same room up to the scale the camera-height assumption introduces
        scale = 1.6 / s.camera_height_m
        vis = g.visibility_polygon(s.polygon_m, s.occluders_m)
        assert abs(g.polygon_area(b.polygon_m)) == pytest.approx(abs(g.polygon_area(vis)) * scale**2, rel=1e-3)


def test_every_command_has_help(capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"synth", "train", "evaluate", "predict", "trial", "sweep", "ablate", "report", "mlflow-server"} <= set(
        sub.choices)
    for name in sub.choices:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
    assert "--space" in capsys.readouterr().out


def test_bad_data_spec_is_a_clean_error(tmp_path, capsys):
    rc = main(["train", "--data", "imagenet:/x", "--width", "128", "--out", str(tmp_path)])
    assert rc == 2 and "unknown dataset 'imagenet'" in capsys.readouterr().err
    rc = main(["train", "--data", "zind:/no/such/folder", "--width", "128", "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
