"""The renderer demo end to end: pictures are written and the fit recovers the scene."""

from pathlib import Path

from PIL import Image

from qsgf import demo
from qsgf.cli import main


def test_demo_fits_tabletop(tmp_path):
    r = demo.run(demo.DemoConfig(out=tmp_path, size=48, views=2, steps=40))
    assert r["loss_last"] < 0.5 * r["loss_first"]
    assert r["psnr_fitted"] > r["psnr_start"] + 8.0
    for key in ("scene_png", "fit_png"):
        with Image.open(r[key]) as im:
            assert im.size[0] > 4 * 48 and im.mode == "RGB"


def test_cli_demo_and_help(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--size", "32", "--views", "1", "--steps", "3"]) == 0
    out = capsys.readouterr().out
    assert "forward" in out and "PSNR" in out
    assert Path(tmp_path, "scene.png").exists()
    assert main(["demo", "--steps", "0"]) == 2


def test_doctor_passes_here(capsys):
    # CI installs both simulators and their renderers, so every check must pass.
    code = main(["doctor"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "robosuite / MuJoCo" in out and "ManiSkill3 / SAPIEN" in out
