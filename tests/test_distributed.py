"""Two processes on 127.0.0.1 under `jax.distributed` (CPU, gloo): a sharded Monte Carlo gives the one-process summary."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from qpclbf_jax.sweep import monte_carlo, summarise

from .test_montecarlo import member

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NUM_MEMBERS, CHUNK, SEED = 13, 2, 11  # 13 members over 2 devices in chunks of 2 per device: 4 calls, the last one padded

_WORKER = textwrap.dedent(f"""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives across processes
    port, process_id = sys.argv[1], int(sys.argv[2])
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{{port}}", num_processes=2, process_id=process_id,
                               initialization_timeout=90)
    import numpy as np
    from jax.experimental import multihost_utils
    from qpclbf_jax.sweep import monte_carlo, summarise
    from tests.test_montecarlo import member
    assert jax.process_count() == 2 and len(jax.devices()) == 2 and len(jax.local_devices()) == 1, jax.devices()
    result = monte_carlo(member, jax.random.PRNGKey({SEED}), {NUM_MEMBERS}, chunk_size={CHUNK}, shard=True)
    devices = len(result.outputs["rmse"].sharding.device_set)
    outputs = multihost_utils.process_allgather(result.outputs, tiled=True)
    outputs = {{k: np.asarray(v).tolist() for k, v in outputs.items()}}
    print(json.dumps({{"process": process_id, "devices": devices, "outputs": outputs,
                       "summary": summarise({{k: np.asarray(v) for k, v in outputs.items()}})}}))
    jax.distributed.shutdown()
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_sharded_monte_carlo_matches_one_process():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env.update(PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), JAX_PLATFORMS="cpu")
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-c", _WORKER, str(port), str(i)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=300)  # bounded: a hung coordinator fails the test, never the suite
            assert p.returncode == 0, err[-3000:]
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    single = monte_carlo(member, jax.random.PRNGKey(SEED), NUM_MEMBERS)
    expected = summarise(single.outputs)
    for res in results:
        assert res["devices"] == 2
        for name, values in single.outputs.items():
            np.testing.assert_allclose(res["outputs"][name], np.asarray(values), rtol=0, atol=1e-12)
        for name, stats in expected.items():
            for stat, value in stats.items():
                assert abs(res["summary"][name][stat] - value) <= 1e-12, (name, stat, res["summary"][name][stat], value)
