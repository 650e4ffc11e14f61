"""Realizations spread over devices (jamjax.engine.devices): the placement rule, clear refusals, and a
2-device run (forced CPU host devices, in a subprocess) that must equal the single-device run."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from jamjax.engine import Engine, Protocol, System
from jamjax.engine.devices import BatchPlacement, devices_for_batch, forced_host_env

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(n=48, mu=0.2)
PROTO = dict(phi_init=0.3, rate=2e-4, ke_per_mass=1e-14, max_steps=1000)
SEED = 3


@pytest.mark.parametrize(
    "n_dev, batch, want", [(1, 10, 1), (2, 4, 2), (2, 5, 1), (2, 10, 2), (4, 6, 3), (8, 10, 5), (4, 2, 2), (3, 1, 1)]
)
def test_auto_rule_largest_divisor(n_dev, batch, want):
    assert devices_for_batch(n_dev, batch) == want


def test_bad_device_specs_are_clear_errors():
    n = len(jax.local_devices())
    with pytest.raises(ValueError, match="only"):
        BatchPlacement(n + 1)
    for bad in (0, -1, True, "gpu", [], [0, 1], 1.5):
        with pytest.raises(ValueError):
            BatchPlacement(bad)
    d = jax.local_devices()[0]
    with pytest.raises(ValueError, match="twice"):
        BatchPlacement([d, d])
    with pytest.raises(ValueError):
        devices_for_batch(2, 0)
    with pytest.raises(ValueError):
        forced_host_env(0)


def test_forced_host_env_replaces_only_its_flag():
    env = forced_host_env(3, {"XLA_FLAGS": "--xla_cpu_foo=1 --xla_force_host_platform_device_count=7", "A": "b"})
    assert env["A"] == "b"
    assert env["XLA_FLAGS"].split() == ["--xla_cpu_foo=1", "--xla_force_host_platform_device_count=3"]


def test_one_device_places_nothing():
    """Auto on a one-device process, and an explicit count of 1: the state is left as JAX made it."""
    eng = Engine(System(**SMALL), Protocol(**PROTO))
    assert eng.placement.mesh(2) is None and Engine(System(**SMALL), devices=1).placement.mesh(2) is None
    tree = {"a": np.zeros((2, 3)), "s": np.zeros(())}
    assert eng.placement.put(tree, 2) is tree


# runs with 2 forced CPU host devices; prints one JSON line
CHILD = textwrap.dedent("""
    import json, sys
    import jax
    import numpy as np
    from jamjax.engine import Engine, Protocol, System
    from jamjax.engine.devices import BatchPlacement, shard_rows, spread

    arg = json.loads(sys.argv[1])
    sc, pr, seed = System(**arg["system"]), Protocol(**arg["protocol"]), arg["seed"]
    out = {"device_count": jax.device_count(), "platform": jax.devices()[0].platform}
    # reference: everything on one device
    ref, st1 = Engine(sc, pr, chunk=500, devices=1).run(2, seed=seed)
    # auto over 2 devices, with a list sized for phi 0.35 so that it overflows: the reallocated state
    # must be placed again on both devices
    eng = Engine(sc, pr, chunk=500, capacity_multiplier=1.0, phi_alloc=0.35)
    st0 = eng.init(2, seed=seed)
    out["kernel"] = eng.kernel
    # the native kernel is an FFI call: without shard_map the partitioner would gather the batch for it
    out["all_gathers"] = eng.lower(st0).compile().as_text().count("all-gather")
    out["init_spread"] = spread(st0)
    out["init_rows"] = shard_rows(st0.dof.s)
    out["init_hist_rows"] = shard_rows(st0.hist)
    out["scalar_replicated"] = st0.overflow.sharding.is_fully_replicated
    res, st2 = eng.run(state=st0)
    out["end_spread"] = spread(st2)
    out["end_rows"] = shard_rows(st2.nbrs.idx)
    out["reallocations"] = res.reallocations
    out["phi_1"], out["phi_2"] = ref.phi_J, res.phi_J
    out["steps_1"], out["steps_2"] = ref.steps, res.steps
    out["max_ds"] = float(np.max(np.abs(np.asarray(st1.dof.s) - np.asarray(st2.dof.s))))
    out["p_1"], out["p_2"] = np.asarray(st1.pressure).tolist(), np.asarray(st2.pressure).tolist()
    # an explicit device count refuses an uneven batch, auto falls back to the largest divisor
    try:
        Engine(sc, pr, devices=2).init(3)
        out["uneven"] = "accepted"
    except ValueError as e:
        out["uneven"] = str(e)
    out["auto_3"] = BatchPlacement().count(3)
    print("RESULT " + json.dumps(out))
""")


@pytest.fixture(scope="module")
def two_devices():
    """Compiles the 48-sphere scene's chunk three times (one device, 2 devices, after reallocation): ~40 s."""
    r = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps({"system": SMALL, "protocol": PROTO, "seed": SEED})],
        capture_output=True,
        text=True,
        env={**forced_host_env(2), "PYTHONPATH": str(ROOT)},
        cwd=ROOT,
        timeout=300,
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT ") :])


@pytest.mark.slow
def test_two_host_devices_hold_one_realization_each(two_devices):
    d = two_devices
    assert d["device_count"] == 2 and d["platform"] == "cpu"
    assert d["init_spread"] == 2 and d["end_spread"] == 2
    assert d["init_rows"] == {"0": 1, "1": 1} and d["init_hist_rows"] == {"0": 1, "1": 1}
    assert d["scalar_replicated"]
    assert d["reallocations"] >= 1  # the reallocation branch ran, and the state stayed on both devices
    assert d["end_rows"] == {"0": 1, "1": 1}


@pytest.mark.slow
def test_two_devices_give_the_single_device_result(two_devices):
    d = two_devices
    assert d["steps_1"] == d["steps_2"]
    assert d["phi_1"][0] != d["phi_1"][1]  # two different realizations, not one copied
    np.testing.assert_allclose(d["phi_2"], d["phi_1"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(d["p_2"], d["p_1"], rtol=1e-8, atol=1e-20)
    assert d["max_ds"] < 1e-10
    assert d["phi_1"][0] > 0.31  # the box really was compressed (not a trivially equal start state)


@pytest.mark.slow
def test_native_kernel_runs_split_not_gathered(two_devices):
    """Each device runs its own lanes through the kernel (shard_map): no all-gather in the chunk."""
    assert two_devices["kernel"] in ("native", "jax")
    assert two_devices["all_gathers"] == 0


@pytest.mark.slow
def test_uneven_batch_refused_or_auto_divisor(two_devices):
    assert "cannot be split evenly over 2 devices" in two_devices["uneven"]
    assert two_devices["auto_3"] == 1
