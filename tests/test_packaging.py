"""What an installed dare-jax holds: the shipped weights and cards travel as package data."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from dare_jax.core.shipped import SHIPPED, shipped_card, shipped_weights

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_files_are_found_with_their_cards():
    import dare_jax as dj

    for planner in SHIPPED:
        assert shipped_weights(planner).is_file() and shipped_card(planner).is_file()
    assert dj.shipped_weights("dare") == shipped_weights("dare")  # the public API names it
    from dare_jax.core.errors import DareError

    with pytest.raises(DareError, match="no shipped weights"):
        shipped_weights("nearest")


def test_the_wheel_carries_the_shipped_weights_and_finds_them_from_anywhere(tmp_path):
    """Build the wheel, unpack it, and import dare-jax from the unpacked copy in another folder:
    the weights are found there, not through the source tree."""
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "w"), str(ROOT)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = (tmp_path / "w").glob("dare_jax-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for f in SHIPPED.values():
            assert f"dare_jax/shipped/{f}" in names and f"dare_jax/shipped/{Path(f).stem}.md" in names
        z.extractall(tmp_path / "site")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import dare_jax; "
            "from dare_jax.core.shipped import shipped_weights as w; "
            "assert dare_jax.__file__.startswith(sys.argv[1]), dare_jax.__file__; "
            "print(w('dare').stat().st_size, w('ariadne').stat().st_size, w('dare').resolve())")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "site")], cwd=elsewhere, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    size_dare, size_ariadne, where = r.stdout.split()
    assert int(size_dare) == shipped_weights("dare").stat().st_size
    assert int(size_ariadne) == shipped_weights("ariadne").stat().st_size
    assert where.startswith(str(tmp_path / "site"))


def test_every_imported_package_is_declared():
    """Each third-party module dare_jax imports (at the top or inside a function) belongs to a
    distribution that pyproject.toml declares as a dependency."""
    import ast
    import importlib.metadata as md
    import re
    import tomllib

    declared = {re.split(r"[<>=!~\[ ;]", d, maxsplit=1)[0].lower().replace("_", "-")
                for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]}
    dists = md.packages_distributions()
    missing = {}
    for f in (ROOT / "dare_jax").rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else []
            for name in names:
                top = name.split(".")[0]
                if top == "dare_jax" or top in sys.stdlib_module_names:
                    continue
                owners = {d.lower().replace("_", "-") for d in dists.get(top, [top])}
                if not owners & declared:
                    missing.setdefault(top, set()).add(str(f.relative_to(ROOT)))
    assert not missing, missing
