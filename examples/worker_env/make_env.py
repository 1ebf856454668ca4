"""Make an environment for worker mode (a model that runs in another interpreter).

Usage::

    python examples/worker_env/make_env.py ENV                      # venv without pip, numpy linked
    python examples/worker_env/make_env.py ENV --pip numpy 'torch==2.1.*'   # packages from the registry
    python examples/worker_env/make_env.py ENV --python python3.10 --pip numpy 'torch==2.1.*'
    python examples/worker_env/make_env.py ENV --no-numpy           # a bare env (numpy missing)

Without ``--pip`` the environment is made offline: ``python -m venv --without-pip ENV`` from the
base interpreter of the one running this script, and this interpreter's own ``numpy`` package
folders are made importable there through symbolic links in ``ENV/linked-packages`` and a ``.pth``
file in ENV's site-packages. Nothing else of this interpreter is visible there: not torch, not the
testbed. (Linking needs the same Python version on both sides; for another version use ``--pip
numpy``.) It prints the environment's python, to pass after ``@`` in ``--model SPEC@PYTHON``.

Standard library only, so the tests import it (``tests/test_worker.py`` builds its environment
with :func:`make_env`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

LINK_DIR = "linked-packages"


def base_interpreter() -> str:
    """The interpreter this one was made from (itself when it is not a venv)."""
    return str(getattr(sys, "_base_executable", None) or sys.executable)


def env_python(env: Path) -> Path:
    """The python of environment ``env``."""
    return env / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _run(cmd: Sequence[str]) -> str:
    done = subprocess.run(list(cmd), capture_output=True, text=True)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"{' '.join(cmd)} failed (exit status {done.returncode}): {tail[0]}")
    return done.stdout


def numpy_folders() -> list[Path]:
    """This interpreter's numpy package folders: numpy, numpy.libs (bundled libraries, when the
    wheel has them) and its .dist-info (so importlib.metadata finds the version)."""
    import numpy

    pkg = Path(numpy.__file__).resolve().parent
    site = pkg.parent
    out = [pkg]
    libs = site / "numpy.libs"
    if libs.is_dir():
        out.append(libs)
    out += sorted(site.glob(f"numpy-{numpy.__version__}.dist-info"))
    return out


def link_numpy(env: Path) -> Path:
    """Make this interpreter's numpy importable in ``env`` (same Python version); the link folder."""
    py = env_python(env)
    out = _run([str(py), "-c", "import sys, sysconfig; print(sys.version_info[0], sys.version_info[1]); print(sysconfig.get_paths()['purelib'])"])
    version_line, purelib = out.strip().splitlines()
    theirs, ours = tuple(int(v) for v in version_line.split()), sys.version_info[:2]
    if theirs != ours:
        raise RuntimeError(
            f"{py} is Python {theirs[0]}.{theirs[1]}, this interpreter {ours[0]}.{ours[1]}: its numpy cannot be "
            "linked there (compiled for another version); pass --pip numpy instead"
        )
    links = env / LINK_DIR
    links.mkdir(exist_ok=True)
    for folder in numpy_folders():
        target = links / folder.name
        if target.is_symlink() or target.exists():
            target.unlink()
        target.symlink_to(folder, target_is_directory=True)
    site = Path(purelib)
    site.mkdir(parents=True, exist_ok=True)
    (site / f"{LINK_DIR}.pth").write_text(str(links.resolve()) + "\n")
    return links


def make_env(env: Path | str, python: str | None = None, pip: Sequence[str] = (), numpy: bool = True) -> Path:
    """Create environment ``env`` and return its python.

    Args:
        env: the folder to create (an existing environment there is reused).
        python: the interpreter to make it from (default: :func:`base_interpreter`).
        pip: packages to install from the registry (then the env gets pip, and nothing is linked).
        numpy: without ``pip``, link this interpreter's numpy into it (False: a bare env).
    """
    env = Path(env)
    base = python or base_interpreter()
    if pip:
        _run([base, "-m", "venv", str(env)])
        _run([str(env_python(env)), "-m", "pip", "install", *pip])
    else:
        _run([base, "-m", "venv", "--without-pip", str(env)])
        if numpy:
            link_numpy(env)
    return env_python(env)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env", type=Path, help="folder of the new environment")
    parser.add_argument("--python", help="interpreter to make it from (default: this one's base interpreter)")
    parser.add_argument("--pip", nargs="+", default=(), metavar="PKG", help="install these from the registry instead of linking numpy")
    parser.add_argument("--no-numpy", action="store_true", help="link nothing (an env without numpy)")
    args = parser.parse_args(argv)
    try:
        py = make_env(args.env, args.python, args.pip, numpy=not args.no_numpy)
    except (RuntimeError, OSError) as err:
        print(f"make_env: error: {err}", file=sys.stderr)
        return 2
    print(py)
    return 0


if __name__ == "__main__":
    sys.exit(main())
