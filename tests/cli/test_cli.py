"""The command line: contract of ``deepsim match`` and one-line errors for every bad input."""

import subprocess
import sys

import imagecodecs
import numpy as np
import pytest
import tifffile

from service.cli import main
from service.synthetic import random_dot_scene


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("pair")
    s = random_dot_scene(96, seed=2)
    left, right = s.as_uint(8)
    imagecodecs.imwrite(str(d / "left.png"), left)
    imagecodecs.imwrite(str(d / "right.png"), right)
    return d


def run(args, capsys):
    rc = main(args)
    err = capsys.readouterr().err
    return rc, err


def match_args(pair, out, *extra):
    return ["match", str(pair / "left.png"), str(pair / "right.png"), "--out", str(out), "--quiet", *extra]


def expect_error(capsys, args, fragment):
    rc, err = run(args, capsys)
    assert rc == 2, err
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith("deepsim: error:"), err
    assert fragment in lines[0], lines[0]
    assert "Traceback" not in err


def test_console_script_runs(pair, tmp_path):
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "service.cli", *match_args(pair, out, "--disp-min", "-12", "--disp-max", "16")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    for name in ("disparity.tif", "similarity.tif", "occlusion.tif", "metadata.json"):
        assert (out / name).is_file()
    assert tifffile.imread(out / "disparity.tif").shape == (96, 96)


def test_preview_sheet(pair, tmp_path, capsys):
    """preview.png by default (a sheet larger than the image, with colour), none with --no-preview."""
    import json

    rc, err = run(match_args(pair, tmp_path / "o", "--disp-min", "-12", "--disp-max", "16"), capsys)
    assert rc == 0, err
    png = imagecodecs.imread(str(tmp_path / "o" / "preview.png"))
    assert png.ndim == 3 and png.shape[0] > 96 * 2 and png.shape[1] > 96 * 2
    rgb = png[..., :3].astype(int)
    assert (np.abs(rgb[..., 0] - rgb[..., 2]) > 60).mean() > 0.02, "the disparity panel is in colour"
    meta = json.loads((tmp_path / "o" / "metadata.json").read_text())
    assert "preview.png" in meta["outputs"] and meta["timings_s"]["preview"] > 0
    rc, err = run(match_args(pair, tmp_path / "n", "--disp-min", "-12", "--disp-max", "16", "--no-preview"), capsys)
    assert rc == 0, err
    assert not (tmp_path / "n" / "preview.png").exists() and (tmp_path / "n" / "disparity.tif").is_file()
    assert "preview.png" not in json.loads((tmp_path / "n" / "metadata.json").read_text())["outputs"]


def test_default_range(pair, tmp_path, capsys):
    """No range given: [-width/8, width/8], recorded, and the pixels whose truth lies inside it match."""
    import json

    rc, err = run(match_args(pair, tmp_path / "o"), capsys)
    assert rc == 0, err
    meta = json.loads((tmp_path / "o" / "metadata.json").read_text())
    assert meta["disparity_range"] == {"min": -12, "max": 12}
    d = tifffile.imread(tmp_path / "o" / "disparity.tif")
    assert np.nanmin(d) >= -12.5 and np.nanmax(d) <= 12.5
    s = random_dot_scene(96, seed=2)
    inside = ~s.occluded & (np.abs(s.disparity) <= 11)
    assert (np.abs(d - s.disparity)[inside] > 1).mean() < 0.02


def test_missing_file(pair, tmp_path, capsys):
    expect_error(
        capsys,
        ["match", str(tmp_path / "nope.png"), str(pair / "right.png"), "--out", str(tmp_path / "o")],
        "no such file",
    )


def test_empty_file(pair, tmp_path, capsys):
    (tmp_path / "empty.png").write_bytes(b"")
    expect_error(
        capsys,
        ["match", str(tmp_path / "empty.png"), str(pair / "right.png"), "--out", str(tmp_path / "o")],
        "empty file",
    )


def test_not_an_image(pair, tmp_path, capsys):
    (tmp_path / "text.png").write_text("hello, not a png")
    expect_error(
        capsys,
        ["match", str(tmp_path / "text.png"), str(pair / "right.png"), "--out", str(tmp_path / "o")],
        "cannot be read",
    )


def test_truncated_image(pair, tmp_path, capsys):
    data = (pair / "left.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 3])
    expect_error(
        capsys,
        ["match", str(tmp_path / "cut.png"), str(pair / "right.png"), "--out", str(tmp_path / "o")],
        "cannot be read",
    )


def test_sizes_differ(pair, tmp_path, capsys):
    imagecodecs.imwrite(str(tmp_path / "small.png"), np.zeros((90, 96), np.uint8))
    expect_error(
        capsys,
        ["match", str(pair / "left.png"), str(tmp_path / "small.png"), "--out", str(tmp_path / "o")],
        "differ in size",
    )


def test_mask_wrong_size(pair, tmp_path, capsys):
    imagecodecs.imwrite(str(tmp_path / "m.png"), np.ones((50, 50), np.uint8))
    expect_error(capsys, match_args(pair, tmp_path / "o", "--left-mask", str(tmp_path / "m.png")), "mask is 50x50")


def test_inverted_range(pair, tmp_path, capsys):
    expect_error(capsys, match_args(pair, tmp_path / "o", "--disp-min", "10", "--disp-max", "-10"), "inverted")


def test_range_wider_than_image(pair, tmp_path, capsys):
    expect_error(
        capsys, match_args(pair, tmp_path / "o", "--disp-min", "-60", "--disp-max", "60"), "wider than the image"
    )


@pytest.mark.parametrize("option, value", [("--p2", "inf"), ("--p1", "nan"), ("--p2", "1e400")])
def test_a_penalty_that_is_not_finite_is_refused(pair, tmp_path, capsys, option, value):
    """Before 2026-12-25 ``--p2 inf`` matched and wrote ``Infinity`` into metadata.json."""
    expect_error(capsys, match_args(pair, tmp_path / "o", option, value), f"{option} '{value}' is not a finite number")
    assert not (tmp_path / "o").exists()


def test_options_that_would_change_nothing_are_refused(pair, tmp_path, capsys):
    """Before 2026-12-25 ``--learned-levels 9`` ran NCC everywhere while the metadata named the
    model, and ``--model ncc --precision int8`` ran as fp32."""
    learned = ("--model", "msaff", "--similarity", "cosine", "--learned-levels", "0,9")
    expect_error(capsys, match_args(pair, tmp_path / "o", *learned), "learned level 9 is not a level")
    expect_error(capsys, ["match", str(pair / "left.png"), str(pair / "right.png"), *learned, "--estimate"], "level 9")
    int8 = ("--model", "ncc", "--precision", "int8")
    expect_error(capsys, match_args(pair, tmp_path / "o", *int8), "model ncc runs no feature graph")
    assert not (tmp_path / "o").exists()


def test_half_range(pair, tmp_path, capsys):
    expect_error(capsys, match_args(pair, tmp_path / "o", "--disp-min", "-3"), "both --disp-min and --disp-max")


def test_image_too_small(tmp_path, capsys):
    img = np.zeros((6, 40), np.uint8)
    imagecodecs.imwrite(str(tmp_path / "a.png"), img)
    expect_error(
        capsys,
        [
            "match",
            str(tmp_path / "a.png"),
            str(tmp_path / "a.png"),
            "--out",
            str(tmp_path / "o"),
            "--disp-min",
            "-2",
            "--disp-max",
            "2",
        ],
        "too small",
    )


def test_too_many_levels(pair, tmp_path, capsys):
    expect_error(
        capsys, match_args(pair, tmp_path / "o", "--levels", "6", "--disp-min", "-4", "--disp-max", "4"), "too small"
    )


def test_all_nodata(pair, tmp_path, capsys):
    imagecodecs.imwrite(str(tmp_path / "zero.png"), np.zeros((96, 96), np.uint8))
    expect_error(capsys, match_args(pair, tmp_path / "o", "--left-mask", str(tmp_path / "zero.png")), "no valid pixel")


def test_float_image_refused(pair, tmp_path, capsys):
    tifffile.imwrite(tmp_path / "f.tif", np.zeros((96, 96), np.float32))
    expect_error(
        capsys,
        ["match", str(tmp_path / "f.tif"), str(pair / "right.png"), "--out", str(tmp_path / "o")],
        "unsupported sample type float32",
    )


def test_int32_image_refused(pair, tmp_path, capsys):
    tifffile.imwrite(tmp_path / "i.tif", np.zeros((96, 96), np.int32))
    expect_error(
        capsys,
        ["match", str(tmp_path / "i.tif"), str(pair / "right.png"), "--out", str(tmp_path / "o")],
        "unsupported sample type int32",
    )


def test_unknown_model(pair, tmp_path, capsys):
    expect_error(capsys, match_args(pair, tmp_path / "o", "--model", "msaff-nope"), "unknown model")


def test_cache_disk_mb(pair, tmp_path, capsys, monkeypatch):
    """--cache-disk-mb 0 computes a stripped level's costs twice and gives the same maps as the
    default, which keeps them on disk in between; a negative allowance is refused in one line."""
    import json
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    maps = []
    for name, extra in (("kept", []), ("twice", ["--cache-disk-mb", "0"])):
        args = match_args(pair, tmp_path / name, "--disp-min", "-12", "--disp-max", "16", "--memory-mb", "0.3", *extra)
        rc, err = run(args + ["--no-preview"], capsys)
        assert rc == 0, err
        maps.append(tifffile.imread(tmp_path / name / "disparity.tif"))
        meta = json.loads((tmp_path / name / "metadata.json").read_text())
        assert max(lvl["strips"] for lvl in meta["levels"]) > 2
    np.testing.assert_array_equal(maps[0], maps[1])
    assert not list(tmp_path.glob("deepsim-seams-*"))  # the kept costs went with the match
    expect_error(capsys, match_args(pair, tmp_path / "o", "--cache-disk-mb", "-1"), "cost_cache_mb")


def test_the_plan_is_what_ran_and_what_the_estimate_said(pair, tmp_path, capsys):
    """metadata.json carries the plan as planned (strict JSON): the levels and their cost ids, no
    feature graph for ncc, and the estimate ``--estimate`` printed; an option that changes
    nothing for the model is run without, with a warning naming it and the plan saying so."""
    import json

    def strict(text):
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in strict JSON"))

    args = ("--model", "ncc", "--similarity", "mlp", "--disp-min", "-8", "--disp-max", "8", "--levels", "2")
    assert main(["match", str(pair / "left.png"), str(pair / "right.png"), *args, "--estimate"]) == 0
    printed = capsys.readouterr()
    assert "--similarity is ignored: model ncc runs no learned similarity" in printed.err, printed.err
    estimate = strict(printed.out)
    rc, err = run(match_args(pair, tmp_path / "o", *args), capsys)
    assert rc == 0 and "--similarity is ignored" in err, err
    meta = strict((tmp_path / "o" / "metadata.json").read_text())
    planned = meta["plan"]
    assert [lv["cost"] for lv in planned["levels"]] == ["ncc:3x3", "ncc:3x3"]
    assert [lv["index"] for lv in meta["levels"]] == [lv["index"] for lv in planned["levels"]] == [1, 0]
    assert planned["feature_graph"] is False and planned["similarity"] is None and meta["model"]["similarity"] is None
    assert planned["ignored"] == {"similarity": "model ncc runs no learned similarity"}
    assert (planned["disp_min"], planned["disp_max"], planned["range_given"]) == (-8, 8, True)
    assert planned["config"] == meta["parameters"] and planned["estimate"] == estimate
    assert estimate["levels"][-1]["shape"] == [96, 96]
