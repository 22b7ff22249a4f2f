"""Rewrite the carried wheels in ``.whl/`` without the parts no device run imports.

The ``device`` tool carries the tracked tree plus ``.whl/`` and refuses a call past 64 MiB in all.
``../shared/device/wheels.sh`` fetches mujoco 3.17.0 (26.7 MB) and mujoco-mjx 3.17.0 (7.3 MB);
of those, 15.8 MB is ``mujoco/experimental/`` (the MuJoCo Studio viewer app: web assets and
Dear ImGui / ImPlot extensions) and 6.1 MB is ``mujoco/mjx/test_data/`` (MJX's own test models).
Neither is imported by ``import mujoco``, ``import mujoco.mjx``, brax or this project: the
project's models are its own MJCF under ``envs/``.

    python benchmarks/slim_wheels.py            # rewrites .whl/ in place; originals to .whl-full/
    python benchmarks/slim_wheels.py --check    # says what would go, changes nothing

Each rewritten wheel keeps its file name (so ``pip install ... .whl/*.whl`` is unchanged) and
its ``RECORD`` loses the lines of the files left out, so pip installs it as any wheel. The
original is moved to ``.whl-full/`` (ignored by git, never carried) and never deleted, so that
``mv .whl-full/*.whl .whl/`` undoes it. A wheel with nothing to leave out is not touched, so a
second run changes nothing.
"""
from __future__ import annotations

import argparse
import fnmatch
import os
import shutil
import sys
import tempfile
import zipfile

# (wheel file pattern, path prefixes inside it that no device run imports)
DROP = (
    ("mujoco-*.whl", ("mujoco/experimental/",)),
    ("mujoco_mjx-*.whl", ("mujoco/mjx/test_data/",)),
)


def dropped(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name.startswith(p) for p in prefixes)


def slim_wheel(src: str, dst: str, prefixes: tuple[str, ...]) -> int:
    """Write ``src`` to ``dst`` without the members under ``prefixes``; returns how many files were
    left out. RECORD lines of left-out files are dropped."""
    n_out = 0
    with zipfile.ZipFile(src) as zin:
        records = [i for i in zin.infolist() if i.filename.endswith(".dist-info/RECORD")]
        if len(records) != 1:
            raise SystemExit(f"{src}: expected one .dist-info/RECORD, found {len(records)}")
        with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as zout:
            for info in zin.infolist():
                if dropped(info.filename, prefixes):
                    n_out += 1
                    continue
                data = zin.read(info)
                if info is records[0]:
                    lines = data.decode("utf-8").splitlines(keepends=True)
                    kept = [ln for ln in lines if not dropped(ln.split(",", 1)[0], prefixes)]
                    data = "".join(kept).encode("utf-8")
                zout.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
    return n_out


def check_wheel(path: str, prefixes: tuple[str, ...]) -> None:
    """A rewritten wheel must read back whole and hold none of what it was to leave out."""
    with zipfile.ZipFile(path) as z:
        bad = z.testzip()
        if bad is not None:
            raise SystemExit(f"{path}: member {bad} does not read back")
        left = [n for n in z.namelist() if dropped(n, prefixes)]
        if left:
            raise SystemExit(f"{path}: still holds {left[0]}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dir", default=".whl", help="the carried wheels (default .whl)")
    p.add_argument("--full-dir", default=".whl-full",
                   help="where the original wheels are moved (default .whl-full, ignored by git)")
    p.add_argument("--check", action="store_true", help="say what would be left out; change nothing")
    args = p.parse_args(argv)
    if not os.path.isdir(args.dir):
        raise SystemExit(f"{args.dir}: no such directory (run ../shared/device/wheels.sh first)")
    names = sorted(os.listdir(args.dir))
    total_before = sum(os.path.getsize(os.path.join(args.dir, n)) for n in names)
    found = False
    for pattern, prefixes in DROP:
        for name in fnmatch.filter(names, pattern):
            found = True
            src = os.path.join(args.dir, name)
            with zipfile.ZipFile(src) as z:
                members = [i for i in z.infolist() if dropped(i.filename, prefixes)]
            if not members:
                print(f"{name}: nothing to leave out (already slim)")
                continue
            mb = sum(i.compress_size for i in members) / 1e6
            if args.check:
                print(f"{name}: would leave out {len(members)} files, {mb:.2f} MB, under {', '.join(prefixes)}")
                continue
            os.makedirs(args.full_dir, exist_ok=True)
            kept_full = os.path.join(args.full_dir, name)
            if os.path.exists(kept_full):
                raise SystemExit(f"{kept_full} exists and {src} is not slim: move one of them aside first")
            fd, tmp = tempfile.mkstemp(suffix=".whl", dir=args.dir)
            os.close(fd)
            try:
                n_out = slim_wheel(src, tmp, prefixes)
                check_wheel(tmp, prefixes)
                shutil.copymode(src, tmp)  # mkstemp made it owner-only
                shutil.move(src, kept_full)  # the original first, so it is never lost
                os.replace(tmp, src)
            finally:
                if os.path.exists(tmp):
                    os.remove(tmp)
            print(f"{name}: left out {n_out} files ({mb:.2f} MB compressed); original in {kept_full}; "
                  f"{os.path.getsize(kept_full) / 1e6:.2f} -> {os.path.getsize(src) / 1e6:.2f} MB")
    if not found:
        print(f"{args.dir}: no mujoco or mujoco_mjx wheel", file=sys.stderr)
        return 1
    total_after = sum(os.path.getsize(os.path.join(args.dir, n)) for n in os.listdir(args.dir))
    print(f"{args.dir}: {total_before / 1e6:.2f} -> {total_after / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
