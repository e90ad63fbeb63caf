"""What the GPU check needs from the machine's Python, what it has, and which wheels in .whl/ fill the gap.

Run by scripts/gpu-check.sh with the machine's own interpreter (no project imports: this runs before any
of the project's dependencies are known to exist). Prints one line per finding; ``--plan`` lists the wheels
to install (one path per line), ``--check`` exits 1 with one line naming what is still missing.
"""

from __future__ import annotations

import importlib.util
import re
import sys
import sysconfig
from pathlib import Path

# Import name -> distribution name (the wheel's file name starts with it, normalized).
NEEDED = {
    "torch": "torch", "numpy": "numpy", "scipy": "scipy", "pandas": "pandas", "matplotlib": "matplotlib",
    "pytest": "pytest", "cloudpickle": "cloudpickle", "gymnasium": "gymnasium",
    "farama_notifications": "farama-notifications", "mujoco": "mujoco", "glfw": "glfw", "OpenGL": "pyopengl",
    "typing_extensions": "typing-extensions", "tyro": "tyro", "docstring_parser": "docstring-parser",
    "typeguard": "typeguard", "submitit": "submitit",
    "tensorboard": "tensorboard",
}
# torch comes with the machine (its CUDA build); a wheel never replaces it.
NEVER_INSTALLED = {"torch"}
# What GPU images usually lack (the rest, numpy to tensorboard, ship with them): what gpu-wheels.sh
# downloads by default, which keeps .whl/ small enough to carry.
USUALLY_MISSING = ("gymnasium", "farama-notifications", "mujoco", "glfw", "pyopengl", "tyro", "docstring-parser",
                   "typeguard", "submitit")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def missing_modules() -> list[str]:
    """Import names from :data:`NEEDED` this interpreter cannot find."""
    return [mod for mod in NEEDED if importlib.util.find_spec(mod) is None]


def wheel_compatible(path: Path) -> bool:
    """Whether a wheel's tags fit this interpreter (pure wheels always do)."""
    parts = path.stem.split("-")
    if len(parts) < 5:
        return False
    py, plat = parts[-3], parts[-1]
    if plat == "any":
        return True
    here = f"cp{sys.version_info.major}{sys.version_info.minor}"
    machine = sysconfig.get_platform().split("-")[-1]  # x86_64 / aarch64
    return here in py.split(".") and machine in plat


def plan(wheel_dir: Path) -> tuple[list[Path], list[str]]:
    """Wheels to install for the missing modules, and the distributions with no usable wheel."""
    wheels = sorted(wheel_dir.glob("*.whl")) if wheel_dir.is_dir() else []
    chosen, lacking = [], []
    for mod in missing_modules():
        dist = NEEDED[mod]
        if dist in NEVER_INSTALLED:
            lacking.append(f"{dist} (the machine's own CUDA build is used, never a wheel)")
            continue
        fits = [w for w in wheels if _norm(w.name.split("-")[0]) == _norm(dist) and wheel_compatible(w)]
        if fits:
            chosen.append(fits[-1])
        else:
            lacking.append(dist)
    # mujoco's own wheels (mujoco-core, ...) come along with it: every compatible wheel of that family.
    if any(_norm(w.name.split("-")[0]) == "mujoco" for w in chosen):
        chosen += [w for w in wheels if _norm(w.name.split("-")[0]).startswith("mujoco_") and wheel_compatible(w)]
    return chosen, lacking


def main(argv: list[str]) -> int:
    mode, wheel_dir = argv[1], Path(argv[2] if len(argv) > 2 else ".whl")
    if mode == "--plan":
        chosen, _ = plan(wheel_dir)
        print("\n".join(str(w) for w in chosen))
        return 0
    if mode == "--report":
        missing = missing_modules()
        have = [m for m in NEEDED if m not in missing]
        chosen, lacking = plan(wheel_dir)
        print(f"python {sys.version.split()[0]} ({sysconfig.get_platform()}) at {sys.executable}")
        print(f"has: {', '.join(NEEDED[m] for m in have) or 'none of them'}")
        print(f"lacks: {', '.join(NEEDED[m] for m in missing) or 'nothing'}")
        print(f"would install from {wheel_dir}/: {', '.join(w.name for w in chosen) or 'nothing'}")
        if lacking:
            print(f"still missing after that: {', '.join(lacking)}")
        return 0
    if mode == "--check":
        missing = missing_modules()
        if missing:
            print(f"gpu-check: missing Python packages: {', '.join(NEEDED[m] for m in missing)} (no compatible "
                  f"wheel in {wheel_dir}/: run scripts/gpu-wheels.sh where PyPI is reachable)", file=sys.stderr)
            return 1
        return 0
    print(f"usage: {argv[0]} --report|--plan|--check [WHEEL_DIR]", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
