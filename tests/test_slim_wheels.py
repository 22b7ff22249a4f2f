"""benchmarks/slim_wheels.py: the carried wheels lose only what no device run imports."""
import os
import zipfile

import pytest

from benchmarks import slim_wheels

MUJOCO = "mujoco-3.17.0-cp312-cp312-manylinux_2_28_x86_64.whl"
MJX = "mujoco_mjx-3.17.0-py3-none-any.whl"


def make_wheel(path, files):
    record = "".join(f"{name},sha256=x,{len(data)}\n" for name, data in files.items())
    dist = os.path.basename(path).split("-")[0] + "-3.17.0.dist-info/RECORD"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            z.writestr(name, data)
        z.writestr(dist, record + f"{dist},,\n")


def members(path):
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in z.namelist()}


def test_slim_leaves_out_only_the_named_parts_and_keeps_the_originals(tmp_path, capsys):
    whl, full = tmp_path / ".whl", tmp_path / ".whl-full"
    whl.mkdir()
    mj = {"mujoco/__init__.py": b"x = 1\n", "mujoco/libmujoco.so.3.17.0": b"\0" * 4000,
          "mujoco/experimental/studio/web/app.js": b"a" * 5000, "mujoco/experimental/__init__.py": b""}
    mjx = {"mujoco/mjx/__init__.py": b"", "mujoco/mjx/_src/io.py": b"y = 2\n",
           "mujoco/mjx/test_data/humanoid/humanoid.xml": b"<mujoco/>" * 500}
    make_wheel(whl / MUJOCO, mj)
    make_wheel(whl / MJX, mjx)
    (whl / "brax-0.14.2-py3-none-any.whl").write_bytes(b"untouched")
    os.chmod(whl / MUJOCO, 0o644)
    originals = {n: (whl / n).read_bytes() for n in (MUJOCO, MJX)}

    assert slim_wheels.main(["--dir", str(whl), "--full-dir", str(full)]) == 0
    got = members(whl / MUJOCO)
    assert set(got) == {"mujoco/__init__.py", "mujoco/libmujoco.so.3.17.0", "mujoco-3.17.0.dist-info/RECORD"}
    assert got["mujoco/libmujoco.so.3.17.0"] == mj["mujoco/libmujoco.so.3.17.0"]
    record = got["mujoco-3.17.0.dist-info/RECORD"].decode()
    assert "mujoco/__init__.py," in record and "experimental" not in record
    assert set(members(whl / MJX)) == {"mujoco/mjx/__init__.py", "mujoco/mjx/_src/io.py",
                                       "mujoco_mjx-3.17.0.dist-info/RECORD"}
    # the originals are kept byte for byte, the other wheels left alone, the mode kept
    assert {n: (full / n).read_bytes() for n in (MUJOCO, MJX)} == originals
    assert (whl / "brax-0.14.2-py3-none-any.whl").read_bytes() == b"untouched"
    assert os.stat(whl / MUJOCO).st_mode & 0o777 == 0o644
    assert sorted(os.listdir(whl)) == sorted([MUJOCO, MJX, "brax-0.14.2-py3-none-any.whl"])  # no temp left

    # a second run changes nothing
    slim = {n: (whl / n).read_bytes() for n in (MUJOCO, MJX)}
    capsys.readouterr()
    assert slim_wheels.main(["--dir", str(whl), "--full-dir", str(full)]) == 0
    assert "already slim" in capsys.readouterr().out
    assert {n: (whl / n).read_bytes() for n in (MUJOCO, MJX)} == slim


def test_check_changes_nothing_and_a_kept_original_is_never_overwritten(tmp_path, capsys):
    whl, full = tmp_path / ".whl", tmp_path / ".whl-full"
    whl.mkdir()
    full.mkdir()
    make_wheel(whl / MUJOCO, {"mujoco/__init__.py": b"", "mujoco/experimental/a.so": b"b" * 100})
    before = (whl / MUJOCO).read_bytes()
    assert slim_wheels.main(["--dir", str(whl), "--full-dir", str(full), "--check"]) == 0
    assert "would leave out 1 files" in capsys.readouterr().out
    assert (whl / MUJOCO).read_bytes() == before and not os.listdir(full)
    (full / MUJOCO).write_bytes(b"an earlier original")
    with pytest.raises(SystemExit, match="exists"):
        slim_wheels.main(["--dir", str(whl), "--full-dir", str(full)])
    assert (whl / MUJOCO).read_bytes() == before and (full / MUJOCO).read_bytes() == b"an earlier original"


def test_missing_dir_and_no_mujoco_wheel_are_clear(tmp_path, capsys):
    with pytest.raises(SystemExit, match="wheels.sh"):
        slim_wheels.main(["--dir", str(tmp_path / "absent")])
    (tmp_path / "w").mkdir()
    assert slim_wheels.main(["--dir", str(tmp_path / "w")]) == 1
    assert "no mujoco" in capsys.readouterr().err
