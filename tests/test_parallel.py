"""Scale-out (`vservo.parallel`): inline, a spawned process pool and a local Ray cluster give the serial results."""
import contextlib
import io
import json
import os
import re
import sys
import time

import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.kinematics import HOME
from vservo.cli import main
from vservo.parallel import MAX_WORKERS, RAY_MISSING, check_workers, open_executor
from vservo.resolution.critic import FuzzyCritic

TIMINGS = ("us_per_step", "iterations_per_s", "frame_to_command_ms", "command_period_ms", "profile_ms")
EVALUATE = ["evaluate", "--pairs", "230", "--postures", "random", "--seed", "4", "--resolvers", "critic,pinv,dls,lqr"]
SERVO = ["servo", "--trials", "3", "--max-iter", "8", "--seed", "3", "--resolver", "pinv", "--scenario", "effects",
         "--render", "exact"]  # the exact render: the scale-out, not the render, is under test
#: Exit status of each serial run: 8 iterations are too few for SERVO's trials to converge (status 1).
STATUS = {"evaluate": 0, "servo": 1}


# ---------------------------------------------------------------------------- worker functions (importable by name)
def weighted(shared, x):
    return shared @ x


def whose(shared, _item):
    return os.getpid(), id(shared)


def signal_masks(_item):
    """(blocked, ignored) signal bit masks of this worker process (/proc/self/status)."""
    fields = dict(line.split(":\t", 1) for line in open("/proc/self/status").read().splitlines() if ":\t" in line)
    return int(fields["SigBlk"], 16), int(fields["SigIgn"], 16)


def report_then_sleep(flag):
    with open(flag, "w") as f:
        f.write(str(os.getpid()))
    time.sleep(120)


def without_timings(r):
    """The result minus its timing fields, at any depth."""
    if isinstance(r, dict):
        return {k: without_timings(v) for k, v in r.items() if k not in TIMINGS}
    if isinstance(r, list):
        return [without_timings(v) for v in r]
    return r


def run_json(capsys, *argv, status=0):
    assert main([*argv, "--json"]) == status
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def pool():
    with open_executor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def critic(tmp_path_factory):
    """The Riccati-initialised position critic (independent of the shipped, trained file)."""
    path = tmp_path_factory.mktemp("critic") / "riccati.npz"
    FuzzyCritic.from_riccati(load_arm("powercube").position_jacobian(HOME)[1]).save(path)
    return str(path)


@pytest.fixture(scope="module")
def serial(critic):
    """The serial evaluate and servo results, computed once (capsys is per test: stdout captured here)."""
    out = {}
    for name, argv in (("evaluate", [*EVALUATE, "--critic", critic]), ("servo", SERVO)):
        buffer = io.StringIO()
        with contextlib.redirect_stdout(buffer):
            assert main([*argv, "--json"]) == STATUS[name]
        out[name] = json.loads(buffer.getvalue())
    return out


# ---------------------------------------------------------------------------- the executors
def test_inline_and_pool_map_in_item_order_exactly_the_serial_results(pool):
    rng = np.random.default_rng(0)
    matrix = rng.normal(size=(40, 40))
    items = [rng.normal(size=40) for _ in range(25)]
    expected = [matrix @ x for x in items]
    with open_executor(1) as inline:
        assert inline.backend == "inline"
        got_inline = inline.map(weighted, items, shared=matrix)
    got_pool = pool.map(weighted, items, shared=matrix)
    assert pool.backend == "processes"
    for got in (got_inline, got_pool):
        assert len(got) == len(items) and all(np.array_equal(g, e) for g, e in zip(got, expected))
    assert pool.map(abs, [-3, 2, -1]) == [3, 2, 1] and pool.map(abs, []) == []


def test_a_shared_object_is_loaded_once_per_worker_and_reused_across_maps(pool):
    handle = pool.share(np.arange(1000.0))
    seen = pool.map(whose, range(40), shared=handle) + pool.map(whose, range(40), shared=handle)
    per_process = {}
    for pid, ident in seen:
        per_process.setdefault(pid, set()).add(ident)
    assert os.getpid() not in per_process and all(len(ids) == 1 for ids in per_process.values())


def test_a_worker_error_comes_back_as_its_own_type_and_message(pool):
    with pytest.raises(ValueError) as error:
        pool.map(check_workers, [2, 0, 3])
    assert str(error.value) == f"workers must be an integer in 1..{MAX_WORKERS}, got 0"
    assert pool.map(check_workers, [2]) == [2]  # the pool still works


def test_leaving_the_block_by_an_exception_ends_running_tasks(tmp_path):
    flag = tmp_path / "pid"
    with pytest.raises(KeyboardInterrupt), open_executor(2) as ex:
        ex.imap(report_then_sleep, [str(flag)])
        while not flag.exists() or not flag.read_text():
            time.sleep(0.05)
        raise KeyboardInterrupt
    with pytest.raises(ProcessLookupError):
        os.kill(int(flag.read_text()), 0)


@pytest.mark.parametrize("workers", [0, MAX_WORKERS + 1, 1.5, True, "2"])
def test_workers_are_checked(workers):
    with pytest.raises(ValueError, match=f"workers must be an integer in 1..{MAX_WORKERS}"):
        with open_executor(workers):
            pass


@pytest.mark.parametrize("address, message", [("", "--ray: expected local, auto, HOST:PORT or ray://HOST:PORT"),
                                              ("nonsense", "--ray 'nonsense': expected local, auto, HOST:PORT"),
                                              ("auto", "--workers 2 sizes a local cluster (--ray local)")])
def test_ray_addresses_are_checked_before_ray_is_imported(monkeypatch, address, message):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ValueError, match=re.escape(message)):
        with open_executor(2, address):
            pass


def test_a_stop_signal_while_workers_start_is_held_until_they_have_started(monkeypatch):
    import signal

    from vservo import parallel
    events = []

    def stop(signum, _frame):
        events.append("handler")
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        with pytest.raises(KeyboardInterrupt):
            with parallel._spawning():
                os.kill(os.getpid(), signal.SIGTERM)
                events.append("block went on")
            events.append("not reached")
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert events == ["block went on", "handler"]
    assert signal.pthread_sigmask(signal.SIG_BLOCK, set()) == set()  # the mask is back


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_workers_are_born_with_sigint_blocked(pool):
    import signal
    bit = 1 << (signal.SIGINT - 1)
    for blocked, ignored in pool.map(signal_masks, range(4)):
        assert blocked & bit and ignored & bit  # a Ctrl-C to the process group never reaches a worker


# ---------------------------------------------------------------------------- the commands
def test_evaluate_on_two_workers_equals_the_serial_run(capsys, critic, serial):
    parallel = run_json(capsys, *EVALUATE, "--critic", critic, "--workers", "2")
    assert without_timings(parallel) == without_timings(serial["evaluate"])
    assert parallel["results"]["random"]["pinv"]["pairs"] == 230  # three chunks, the last a short one


def test_sim_trials_on_two_workers_equal_the_serial_run_and_record_each_trial(capsys, serial, tmp_path):
    parallel = run_json(capsys, *SERVO, "--workers", "2", "--record", str(tmp_path / "rec"), status=STATUS["servo"])
    assert without_timings(parallel) == without_timings(serial["servo"])
    assert [t["trial"] for t in parallel["per_trial"]] == [0, 1, 2]
    assert len({t["position_error_mm"] for t in parallel["per_trial"]}) == 3  # three different starts
    for i, t in enumerate(parallel["per_trial"]):
        doc = json.loads((tmp_path / "rec" / f"trial_{i:03d}" / "sequence.json").read_text())
        assert doc["trial"] == i and len(doc["frames"]) == t["iterations"]


@pytest.mark.parametrize("argv, message", [
    (["evaluate", "--workers", "0"], "--workers: 0 is outside 1..64"),
    (["evaluate", "--workers", "2.5"], "--workers: '2.5' is not an integer"),
    (["servo", "--workers", "65"], "--workers: 65 is outside 1..64"),
])
def test_bad_workers_are_usage_errors(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--backend", "powercube", "--interface", "virtual", "--workers", "2"],
     "--workers/--ray run simulator trials side by side (--backend sim); --backend powercube drives one arm"),
    (["--backend", "cia402", "--interface", "virtual", "--ray", "local"], "--backend cia402 drives one arm"),
    (["--camera", "0", "--desired", "x.png", "--workers", "2"], "not a live servo"),
    (["--video", "{tmp}/v.mp4", "--workers", "2"], "--video shows the runs from this process"),
    (["--plot", "{tmp}/p.png", "--ray", "local"], "--plot shows the runs from this process"),
])
def test_servo_refuses_workers_where_trials_cannot_run_side_by_side(capsys, tmp_path, argv, message):
    assert main(["servo", *[a.format(tmp=tmp_path) for a in argv]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vservo servo: error: ") and message in err[0]


def test_ray_without_ray_installed_is_one_clear_line(capsys, monkeypatch, critic):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main(["evaluate", "--pairs", "2", "--critic", critic, "--ray", "local"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"vservo evaluate: error: {RAY_MISSING}"]


# ---------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_cluster():
    """A local 2-CPU Ray cluster, started once for the module; executors reuse the connection."""
    ray = pytest.importorskip("ray")
    import logging
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING,
             log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_maps_in_order_with_a_shared_object_and_returns_errors_as_they_were(ray_cluster):
    rng = np.random.default_rng(1)
    matrix = rng.normal(size=(30, 30))
    items = [rng.normal(size=30) for _ in range(12)]
    with open_executor(2, "local") as ex:
        assert ex.backend == "ray"
        handle = ex.share(matrix)
        for _ in range(2):
            got = ex.map(np.dot, items, shared=handle)
            assert all(np.array_equal(g, matrix @ x) for g, x in zip(got, items))
        with pytest.raises(ValueError) as error:
            ex.map(check_workers, [1, 99])
    assert str(error.value) == f"workers must be an integer in 1..{MAX_WORKERS}, got 99"
    assert ray_cluster.is_initialized()  # a connection it did not open is left open


def test_a_shared_array_reaches_a_ray_worker_writeable_as_from_the_pool(ray_cluster, pool):
    """Ray's object store hands out read-only arrays, another type to numba (every worker would compile its
    kernels again): the shared object is copied once per worker, as the pool's pickle gives it.  np.copyto of
    the same values into it raises "assignment destination is read-only" on a read-only array."""
    matrix = np.eye(3)
    with open_executor(2, "local") as ex:
        assert ex.map(np.copyto, [np.eye(3)] * 2, shared=matrix) == [None, None]
    assert pool.map(np.copyto, [np.eye(3)] * 2, shared=matrix) == [None, None]


def test_evaluate_on_ray_equals_the_serial_run(capsys, critic, serial, ray_cluster):
    on_ray = run_json(capsys, *EVALUATE, "--critic", critic, "--ray", "local")
    assert without_timings(on_ray) == without_timings(serial["evaluate"])


def test_training_on_ray_gives_the_local_critic_exactly(ray_cluster):
    """SNAC's batches of a round run as Ray tasks; the fit sums them in batch order: the same critic."""
    from vservo.resolution import snac
    from vservo.resolution.critic import PAPER_REGION, PostureGrid
    arm = load_arm("powercube")
    grid = PostureGrid.uniform(arm.limits.lower, arm.limits.upper, (3, 4, 3, 4, 3))
    config = snac.TrainingConfig(points=400, steps=4, radii=(0.05,), batch=100, pool=100, fit_samples=200,
                                 fit_batches=2, validation=0, max_passes=1, postures="mixed", seed=3)
    plant = snac.ArmPlant(arm, *PAPER_REGION, "mixed", config.pool, config.max_step, np.random.default_rng(0))
    local, remote = (FuzzyCritic.from_riccati_nodes(arm, grid, "position") for _ in range(2))
    snac.train(local, plant, config)
    with open_executor(2, "local") as ex:
        snac.train(remote, plant, config, executor=ex)
    np.testing.assert_array_equal(remote.weights, local.weights)
