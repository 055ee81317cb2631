"""The `meshwave` codec commands end to end: encode / info / decode / eval / demo.

Most runs are in-process (`service.cli.main([...])`); one runs the console script (`meshwave`
when it is on PATH, else `python -m service.cli`) in a subprocess.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from codec.coder import decode
from codec.container import read_stream_info
from codec.io import read_animation, write_animation
from codec.metrics import bpvf, kg_error, max_error, rmse
from service.cli import main
from tests.conftest import grid_animation, need_data, tube
from tests.test_connectivity_labels import oriented

ROOT = Path(__file__).resolve().parents[1]


def run_cli(capsys, *args: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def obj_folder(work) -> Path:
    folder = work / "tube_obj"
    write_animation(tube(16, rings=8, segments=12), folder)
    return folder


@pytest.fixture(scope="module")
def npz_file(work) -> Path:
    path = work / "grid.npz"
    write_animation(grid_animation(9, 11, frames=13, isolated=2, fps=25.0), path)
    return path


@pytest.fixture(scope="module")
def encoded(work, obj_folder) -> Path:
    """The OBJ folder encoded at KG 0.5 % through the CLI (scheme 4,2, 3 levels)."""
    out = work / "tube.mwv"
    assert main(["encode", str(obj_folder), str(out), "--kg", "0.5", "--levels", "3", "-q"]) == 0
    return out


# ------------------------------------------------------------------------------ encode


def test_encode_folder_at_bpvf(capsys, work, obj_folder):
    out = work / "tube_bpvf.mwv"
    code, stdout, err = run_cli(capsys, "encode", obj_folder, out, "--bpvf", "6", "-q")
    assert code == 0, err
    src = read_animation(obj_folder)
    rate = bpvf(out.stat().st_size, src.frames, src.vertices)
    assert abs(rate - 6.0) <= 0.12
    assert f"{out.stat().st_size} bytes" in stdout and "bpvf" in stdout


def test_encode_npz_at_kg(capsys, work, npz_file):
    out = work / "grid.mwv"
    code, stdout, err = run_cli(
        capsys, "encode", npz_file, out, "--kg", "0.5", "--scheme", "2,2", "-q"
    )
    assert code == 0, err
    src = read_animation(npz_file)
    dec = decode(out.read_bytes())
    assert kg_error(src.positions, dec.positions) <= 0.5
    assert oriented(dec.faces) == oriented(src.faces)  # 1.3: LABELLED, another face order
    assert read_stream_info(out.read_bytes()).header.scheme == "2,2"
    assert "KG" in stdout


def test_encode_iid_and_max_error(capsys, work, npz_file):
    out = work / "grid_iid.mwv"
    code, _, err = run_cli(capsys, "encode", npz_file, out, "--max-error", "1e-3", "--iid", "-q")
    assert code == 0, err
    src = read_animation(npz_file)
    assert max_error(src.positions, decode(out.read_bytes()).positions) <= 1e-3


def test_encode_effort(capsys, work, npz_file):
    out = work / "grid_slow.mwv"
    code, _, err = run_cli(capsys, "encode", npz_file, out, "--kg", "0.5", "--effort", "slow", "-q")
    assert code == 0, err
    src = read_animation(npz_file)
    assert kg_error(src.positions, decode(out.read_bytes()).positions) <= 0.5
    with pytest.raises(SystemExit) as exc:  # argparse: unknown effort
        main(["encode", str(npz_file), str(out), "--effort", "ultra"])
    assert exc.value.code != 0
    capsys.readouterr()


def test_info_json(capsys, encoded):
    code, stdout, err = run_cli(capsys, "info", encoded, "--json")
    assert code == 0, err
    doc = json.loads(stdout)
    for key in ("frames", "vertices", "faces", "fps", "scheme", "levels", "chunks"):
        assert key in doc, key
    info = read_stream_info(encoded.read_bytes())
    assert (doc["frames"], doc["vertices"], doc["faces"]) == (16, 98, info.header.faces)
    assert doc["scheme"] == "4,2" and doc["levels"] == 3
    assert doc["fps"] == info.header.fps
    layers = doc["segments"][0]["layers"]  # format 1.2: quality layers (docs/format.md 11)
    assert [c["type"] for c in doc["chunks"]] == [
        "HEADER", "CONNECTIVITY", "SEGMENT", *["LAYER"] * layers
    ]
    assert [c["offset"] for c in doc["chunks"]] == [c.offset for c in info.chunks]


def test_info_text(capsys, encoded):
    code, stdout, _ = run_cli(capsys, "info", encoded)
    assert code == 0
    assert "16 frames" in stdout and "98 vertices" in stdout and "LAYER" in stdout


# ------------------------------------------------------------------------------ decode / eval


@pytest.mark.parametrize("levels", [0, 1, 3])
@pytest.mark.parametrize("fmt", ["folder", "npz"])
def test_decode_levels(capsys, work, encoded, levels, fmt):
    target = work / (f"dec_L{levels}" + (".npz" if fmt == "npz" else ""))
    code, stdout, err = run_cli(capsys, "decode", encoded, target, "--levels", str(levels))
    assert code == 0, err
    back = read_animation(target)
    frames = -(-16 // 2 ** (3 - levels))
    assert back.frames == frames
    assert f"{frames} frames" in stdout
    assert oriented(back.faces) == oriented(read_animation(encoded.parent / "tube_obj").faces)
    expected = decode(encoded.read_bytes(), levels=levels).positions
    np.testing.assert_allclose(back.positions, expected, atol=1e-6)
    if fmt == "npz":  # the folder format has no frame rate
        assert back.fps == pytest.approx(30.0 / 2 ** (3 - levels))


def test_decode_full_rate(capsys, work, encoded):
    target = work / "full.npz"
    code, _, err = run_cli(capsys, "decode", encoded, target, "--levels", "1", "--full-rate")
    assert code == 0, err
    back = read_animation(target)
    assert back.frames == 16 and back.fps == pytest.approx(30.0)
    ref = decode(encoded.read_bytes(), levels=1, full_rate=True).positions
    np.testing.assert_allclose(back.positions, ref, atol=1e-6)


def test_eval_json_matches_metrics(capsys, work, encoded, obj_folder):
    decoded = work / "eval_dec"
    assert run_cli(capsys, "decode", encoded, decoded)[0] == 0
    code, stdout, err = run_cli(capsys, "eval", obj_folder, decoded, "--json")
    assert code == 0, err
    res = json.loads(stdout)
    a, b = read_animation(obj_folder).positions, read_animation(decoded).positions
    assert res["kg"] == pytest.approx(kg_error(a, b), rel=1e-9)
    assert res["rmse"] == pytest.approx(rmse(a, b), rel=1e-9)
    assert res["max_error"] == pytest.approx(max_error(a, b), rel=1e-9)
    assert 0 < res["kg"] <= 0.5 + 1e-3  # the OBJ text rounds the decoded floats slightly


def test_eval_shape_mismatch(capsys, work, encoded, obj_folder):
    coarse = work / "eval_coarse.npz"
    assert run_cli(capsys, "decode", encoded, coarse, "--levels", "0")[0] == 0
    code, _, err = run_cli(capsys, "eval", obj_folder, coarse)
    assert code != 0 and "shape" in err


# ------------------------------------------------------------------------------ errors


def _assert_clean_error(code: int, err: str, *needles: str) -> None:
    assert code != 0
    assert "Traceback" not in err
    assert err.startswith("meshwave ")
    for n in needles:
        assert n in err, (n, err)


def test_missing_input(capsys, work):
    missing = work / "does-not-exist"
    code, _, err = run_cli(capsys, "encode", missing, work / "x.mwv", "-q")
    _assert_clean_error(code, err, "does-not-exist")
    code, _, err = run_cli(capsys, "decode", work / "nothing.mwv", work / "x.npz")
    _assert_clean_error(code, err, "nothing.mwv")


def test_folder_with_different_faces(capsys, work, obj_folder):
    bad = work / "bad_faces"
    shutil.copytree(obj_folder, bad)
    names = sorted(p.name for p in bad.iterdir())
    victim = bad / names[5]
    lines = victim.read_text().splitlines()
    i = [k for k, line in enumerate(lines) if line.startswith("f ")][3]
    lines[i] = "f 1 2 3"
    victim.write_text("\n".join(lines) + "\n")
    code, _, err = run_cli(capsys, "encode", bad, work / "bad.mwv", "-q")
    _assert_clean_error(code, err, names[5], "frame 5", "face")
    assert not (work / "bad.mwv").exists()


def test_nan_coordinates(capsys, work, obj_folder):
    bad = work / "nan_obj"
    shutil.copytree(obj_folder, bad)
    first = bad / sorted(p.name for p in bad.iterdir())[2]
    lines = first.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("v "))
    lines[k + 4] = "v 0.5 nan 0.25"
    first.write_text("\n".join(lines) + "\n")
    code, _, err = run_cli(capsys, "encode", bad, work / "nan.mwv", "-q")
    _assert_clean_error(code, err, first.name)
    assert "non-finite" in err or "NaN" in err or "nan" in err


def test_nan_in_npz(capsys, work):
    anim = tube(4, rings=3, segments=4)
    anim.positions[2, 3, 1] = np.nan
    path = work / "nan.npz"
    np.savez(path, positions=anim.positions, face_indices=anim.faces.indices,
             face_sizes=anim.faces.sizes, fps=np.float64(24.0))
    code, _, err = run_cli(capsys, "encode", path, work / "nan2.mwv", "-q")
    _assert_clean_error(code, err)


def test_empty_mesh(capsys, work):
    empty = work / "empty_obj"
    empty.mkdir()
    for i in range(3):
        (empty / f"frame{i}.obj").write_text("# nothing here\n")
    code, _, err = run_cli(capsys, "encode", empty, work / "empty.mwv", "-q")
    _assert_clean_error(code, err, "empty")


def test_corrupt_stream(capsys, work, encoded):
    data = bytearray(encoded.read_bytes())
    data[len(data) // 2] ^= 0x10
    bad = work / "corrupt.mwv"
    bad.write_bytes(bytes(data))
    for cmd in (["info", bad], ["info", bad, "--json"], ["decode", bad, work / "c.npz"]):
        code, _, err = run_cli(capsys, *cmd)
        _assert_clean_error(code, err, "CRC")
    not_mwv = work / "text.mwv"
    not_mwv.write_text("hello")
    code, _, err = run_cli(capsys, "decode", not_mwv, work / "t.npz")
    _assert_clean_error(code, err)
    truncated = work / "trunc.mwv"
    truncated.write_bytes(encoded.read_bytes()[:-3])
    code, _, err = run_cli(capsys, "decode", truncated, work / "t.npz")
    _assert_clean_error(code, err)


def test_bad_options(capsys, work, obj_folder, encoded):
    code, _, err = run_cli(capsys, "encode", obj_folder, work / "y.mwv", "--scheme", "5,5", "-q")
    _assert_clean_error(code, err, "scheme")
    code, _, err = run_cli(capsys, "decode", encoded, work / "y.npz", "--levels", "7")
    _assert_clean_error(code, err, "levels")
    with pytest.raises(SystemExit) as exc:  # argparse: two targets at once
        main(["encode", str(obj_folder), str(work / "y.mwv"), "--kg", "1", "--bpvf", "2"])
    assert exc.value.code != 0
    capsys.readouterr()


# ------------------------------------------------------------------------------ subprocess


def _console_script() -> list[str]:
    exe = shutil.which("meshwave")
    return [exe] if exe else [sys.executable, "-m", "service.cli"]


def test_demo_console_script_prints_a_table():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [*_console_script(), "demo", "-q"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    heads = [i for i, line in enumerate(lines) if line.split()[:3] == ["level", "bytes", "prefix"]]
    assert len(heads) >= 1, proc.stdout
    for h in heads:
        total = re.search(r"(\d+) bytes", lines[h - 1])  # "target KG ...: N bytes, ..."
        assert total, lines[h - 1]
        rows = []
        for line in lines[h + 1 :]:
            if not line.strip():
                break
            rows.append(line.split())
        level, size, prefix, frames = (np.array([int(r[c]) for r in rows]) for c in range(4))
        np.testing.assert_array_equal(level, np.arange(len(rows)))
        np.testing.assert_array_equal(prefix, np.cumsum(size))  # prefixes grow by each level
        assert prefix[-1] == int(total.group(1))
        assert np.all(np.diff(frames) > 0)
        assert len(rows) >= 2


# ------------------------------------------------------------------------------ real data


def test_real_sequence_end_to_end(capsys, work):
    folder = need_data("walking-cat")
    out = work / "cat.mwv"
    code, _, err = run_cli(capsys, "encode", folder, out, "--max-error", "1e-3", "-q")
    assert code == 0, err
    code, stdout, _ = run_cli(capsys, "info", out, "--json")
    doc = json.loads(stdout)
    assert (doc["frames"], doc["vertices"], doc["faces"]) == (35, 1297, 1285)
    dec = work / "cat_dec"
    assert run_cli(capsys, "decode", out, dec)[0] == 0
    back = read_animation(dec)
    # the polygons survive as given (LABELLED: each with its first corner, in another order)
    assert oriented(back.faces) == oriented(read_animation(folder).faces)
    code, stdout, _ = run_cli(capsys, "eval", folder, dec, "--json")
    assert code == 0
    assert json.loads(stdout)["max_error"] <= 1e-3
    coarse = work / "cat_L1.npz"
    assert run_cli(capsys, "decode", out, coarse, "--levels", "1")[0] == 0
    assert read_animation(coarse).frames == -(-35 // (1 << (doc["levels"] - 1)))
