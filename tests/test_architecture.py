"""The shape of the package: the README's example runs, its module map is the tree, imports have no side
effects, float64 is turned on where the engine needs it, and the code carries no issue numbers or dates."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _python(code: str, timeout: int = 300) -> str:
    """Run ``code`` in a fresh interpreter (no test conftest, no x64 preset); its stdout."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_import_has_no_side_effects():
    out = _python(
        "import sys, warnings\n"
        "import jax, numpy, matplotlib, typer, rich\n"  # what they install themselves is not ours
        "before = list(warnings.filters)\n"
        "import jamjax, jamjax.cli, jamjax.engine, jamjax.grains, jamjax.calibration\n"
        "print(jax.config.jax_enable_x64, 'jax_md' in sys.modules, warnings.filters == before)\n"
        "print(jamjax.System.__module__, jamjax.jam_library.__module__)\n"  # lazy names resolve
    )
    first, second = out.splitlines()
    assert first == "False False True"  # x64 untouched, jax-md not imported, no global warning filter
    assert second == "jamjax.engine.config jamjax.grains.jam"


def test_float64_engine_turns_on_x64_and_float32_leaves_it():
    out = _python(
        "import jax, jamjax as jj\n"
        "jj.Engine(jj.System(n=64, dtype='float32'), jj.Protocol(ke_per_mass=1e-10))\n"
        "print(jax.config.jax_enable_x64)\n"
        "eng = jj.Engine(jj.System(n=64))\n"
        "st = eng.init(1)\n"
        "print(jax.config.jax_enable_x64, st.dof.s.dtype, st.params.contact.mu.dtype)\n"
        "(cal,) = jj.calibrate(sphericity=0.9, roundness=0.8, roughness=0.03, target_phi=0.55)\n"
        "print(cal.converged if hasattr(cal, 'converged') else cal.reachable)\n"
    )
    lines = out.splitlines()
    assert lines[0] == "False"
    assert lines[1] == "True float64 float64"
    assert lines[2] == "True"


def _module_map() -> set[str]:
    block = re.search(r"```\njamjax/\n(.*?)```", README, re.S)
    assert block, "the README has no module map (a code block starting with 'jamjax/')"
    return {line.split()[0].rstrip("/") for line in block.group(1).splitlines() if line.strip()}


def test_readme_module_map_is_the_tree():
    tree = {p.parent.name for p in (ROOT / "jamjax").glob("*/__init__.py")}
    assert _module_map() == tree
    for pkg in tree:  # every room says what it holds
        doc = (ROOT / "jamjax" / pkg / "__init__.py").read_text().lstrip()
        assert doc.startswith('"""'), f"jamjax/{pkg}/__init__.py has no docstring"


@pytest.mark.slow
def test_readme_python_example_runs(tmp_path):
    code = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "phi_J = " in r.stdout and "jammed" in r.stdout


def test_cli_version():
    from typer.testing import CliRunner

    from jamjax import __version__
    from jamjax.cli import app

    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"jamjax {__version__}"


def test_code_carries_no_issue_numbers_or_dates():
    """Code says why, not when: measured numbers and their dates live in docs/reports."""
    pat = re.compile(r"\b(issue|item) \d+\b|\b20\d\d-\d\d-\d\d\b", re.I)
    hits = []
    for d in ("jamjax", "scripts"):
        for p in (ROOT / d).rglob("*.py"):
            for k, line in enumerate(p.read_text().splitlines(), 1):
                if pat.search(line) and "%Y-%m-%d" not in line:
                    hits.append(f"{p.relative_to(ROOT)}:{k}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_float32_frictional_engine_without_x64():
    """A float32 system never turns x64 on, and its frictional jam (history remapped at every rebuild,
    keyed by particle pair) still runs: the pair keys fall back to int32."""
    out = _python(
        "import jax, jamjax as jj\n"
        "pr = jj.Protocol(phi_init=0.3, rate=5e-4, ke_per_mass=1e-10, gain=3e-5, max_steps=3000)\n"
        "r = jj.jam(jj.System(n=64, mu=0.3, dtype='float32'), pr, realizations=1, workers=1)\n"
        "print(jax.config.jax_enable_x64, r.engine['effects']['friction'], r.steps[0] > 0, r.rebuilds > 0)\n"
    )
    assert out.split() == ["False", "True", "True", "True"]


def test_compilation_cache_serves_a_second_process(tmp_path):
    """A second process building the same engine loads every executable from the persistent cache
    (none compiled), and steps to the same state; ``JAMJAX_XLA_CACHE=off`` keeps the cache off. A jnp op
    before the engine (JAX's first compile, which is when JAX decides on the cache) must not turn it off."""
    import json
    import os

    code = (
        "import json, jax, jax.numpy as jnp, jamjax as jj\n"
        "ev = {'hit': 0, 'miss': 0}\n"
        "def on(e, **k):\n"
        "    if e.endswith('cache_hits'): ev['hit'] += 1\n"
        "    if e.endswith('cache_misses'): ev['miss'] += 1\n"
        "jax.monitoring.register_event_listener(on)\n"
        "float(jnp.ones(3).sum())\n"
        "eng = jj.Engine(jj.System(n=64, mu=0.2), jj.Protocol(phi_init=0.3), certify=False)\n"
        "st, k, _ = eng.advance(eng.init(1, seed=3), 200)\n"
        "print(json.dumps({**ev, 'phi': float(eng.phi(st)[0]), 'k': k}))\n"
    )

    def run(setting):
        env = {**os.environ, "JAMJAX_XLA_CACHE": setting}
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(r.stdout.splitlines()[-1])

    cache = tmp_path / "xla"
    first, second = run(str(cache)), run(str(cache))
    assert first["miss"] > 0 and any(cache.iterdir())
    assert second["miss"] == 0 and second["hit"] >= first["miss"] // 2
    assert second["phi"] == first["phi"] and second["k"] == first["k"] == 200
    off = run("off")
    assert off["hit"] == off["miss"] == 0 and off["phi"] == first["phi"]


def test_engine_loads_jax_md_without_its_neural_network_stack():
    """The engine imports jax-md's space, partition and dataclasses only (not flax, e3nn-jax, rigid_body);
    the rest of jax-md still imports on use in the same process, as attribute or as submodule."""
    out = _python(
        "import sys, jamjax.engine.engine\n"
        "print(sorted({'flax', 'e3nn_jax', 'jax_md.nn', 'jax_md.rigid_body', 'jax_md.energy'} & set(sys.modules)))\n"
        "import jax_md\n"
        "from jax_md import smap\n"
        "print(callable(jax_md.quantity.force), callable(smap.pair), jax_md.space is jamjax.engine.engine.space)\n"
    )
    assert out.splitlines() == ["[]", "True True True"]
