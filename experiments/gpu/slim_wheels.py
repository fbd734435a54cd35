"""Shrink the carried wheels to fit the device's 64 MiB transfer limit beside the tree:

    python3 experiments/gpu/slim_wheels.py .gpu-wheels

Rewrites each wheel in DIR without the parts the GPU jobs never import: mujoco's `experimental/` (the studio
viewer, its web client and Dear ImGui bindings, 2/3 of the mujoco wheel) and mujoco-mjx's `test_data/` (meshes of
its own tests), their lines dropped from the wheel's RECORD. `import mujoco` and `mujoco.mjx` do not load either.
Each wheel is written to a temporary file and renamed over the original, so an interrupted run leaves every wheel
whole. Running it again changes nothing."""

import argparse
import os
import pathlib
import sys
import zipfile

DROPPED = ("mujoco/experimental/", "mujoco/mjx/test_data/")


def slim(wheel: pathlib.Path) -> int:
    """Rewrite `wheel` without the DROPPED folders; returns how many entries were dropped."""
    with zipfile.ZipFile(wheel) as source:
        infos = source.infolist()
        kept = [i for i in infos if not i.filename.startswith(DROPPED)]
        if len(kept) == len(infos):
            return 0
        temporary = wheel.with_name(wheel.name + ".partial")
        with zipfile.ZipFile(temporary, "w", zipfile.ZIP_DEFLATED) as target:
            for info in kept:
                data = source.read(info)
                if info.filename.endswith(".dist-info/RECORD"):
                    lines = data.decode().splitlines(keepends=True)
                    data = "".join(line for line in lines if not line.startswith(DROPPED)).encode()
                target.writestr(info, data)
    os.replace(temporary, wheel)
    return len(infos) - len(kept)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=pathlib.Path, help="folder of wheels (.gpu-wheels)")
    args = parser.parse_args(argv)
    wheels = sorted(args.dir.glob("*.whl"))
    if not wheels:
        sys.exit(f"slim_wheels: no *.whl in {args.dir}")
    for wheel in wheels:
        before = wheel.stat().st_size / 2**20
        dropped = slim(wheel)
        print(f"{wheel.name}: {before:.1f} -> {wheel.stat().st_size / 2**20:.1f} MiB ({dropped} entries dropped)")
    print(f"total {sum(w.stat().st_size for w in wheels) / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
