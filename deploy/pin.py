"""Print the pins of tikf's runtime dependencies — every package they need, transitively, at the version installed
in this environment — as a pip constraints file (the image installs them with ``pip install -c``):

    .venv/bin/python deploy/pin.py > deploy/constraints.txt

Test-only dependencies (the ``test`` extra) are left out; a dependency that applies only on another platform
(a marker that does not hold here) is skipped. The build backend (pyproject.toml's ``build-system.requires``,
setuptools and wheel) is pinned too: the image builds tikf without build isolation, from these."""

from __future__ import annotations

import sys
import tomllib
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name


def _version(req: Requirement, why: str) -> str:
    try:
        version = distribution(req.name).version
    except PackageNotFoundError:
        sys.exit(f"pin: {req.name} ({why}) is not installed here; pip install -e . '{req}' first")
    if version not in req.specifier:
        sys.exit(f"pin: {req.name} {version} is installed, {why} wants {req}; pip install '{req}' first")
    return version


def closure(root: str = "tikf") -> dict[str, str]:
    """``{name: version}`` of every package ``root`` needs to run (without ``root``)."""
    seen: dict[str, str] = {}
    todo = [(Requirement(r), frozenset({""})) for r in distribution(root).requires or []]
    done: set[tuple[str, frozenset]] = set()
    while todo:
        req, extras = todo.pop()
        if req.marker is not None and not any(req.marker.evaluate({"extra": e}) for e in extras):
            continue  # an extra's dependency not asked for, or another platform's
        name = canonicalize_name(req.name)
        wanted = frozenset({"", *req.extras})  # the package's own requirements and those of the extras asked for
        if (name, wanted) in done:
            continue
        done.add((name, wanted))
        seen[name] = _version(req, "needed by tikf")
        todo += [(Requirement(r), wanted) for r in distribution(req.name).requires or []]
    return seen


PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def build_backend(pyproject: Path = PYPROJECT) -> dict[str, str]:
    """``{name: version}`` of the build-system requirements."""
    reqs = tomllib.loads(pyproject.read_text())["build-system"]["requires"]
    return {canonicalize_name(Requirement(r).name): _version(Requirement(r), "the build system") for r in reqs}


def main() -> None:
    pins = {**closure(), **build_backend()}
    print("# tikf's runtime dependencies, pinned: made by `python deploy/pin.py > deploy/constraints.txt`;")
    print("# deploy/Dockerfile installs these versions (pip install -r/-c). Remake it after changing pyproject.toml.")
    for name in sorted(pins):
        print(f"{name}=={pins[name]}")


if __name__ == "__main__":
    main()
