"""Runs two Mono-ViFI train steps in one process of a (possibly multi-process) job.

  python tests/distributed_worker.py OUT.npz NUM_PROCESSES PROCESS_ID PORT

Every process builds the same state from the same seed and feeds its own
contiguous slice of the same global batch; process 0 writes the losses and the
final parameters. Used by test_distributed.py (two local processes, CPU
collectives through gloo) against a one-process run.
"""

import sys

import jax

H, W, B = 32, 64, 2


def main(out, num_processes, process_id, port):
  if num_processes > 1:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes, process_id)
  import numpy as np  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import mono_vifi  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import train_step as ts  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import training  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.data import fake  # pylint: disable=import-outside-toplevel

  nets = mono_vifi.Networks.resnet18("small")
  # Adam's epsilon 1 (above every |g|), as step_fixtures.REAL_EPS: with 1e-8 the
  # first steps move each element by ±lr whatever |g| is, so float noise in
  # near-zero gradient components flips whole steps.
  tx = ts.make_optimizer(eps=1.0)
  mesh = training.make_data_mesh()
  sharded = training.batch_sharded(mesh)
  state = ts.create_train_state(nets.init(jax.random.PRNGKey(0), H, W), jax.random.PRNGKey(1), tx)
  state = training.replicate(jax.device_get(state), mesh)
  step = ts.jit_train_step(mesh=mesh, nets=nets, tx=tx,
                           schedule=ts.step_decay_schedule(1e-4, 100, [15]))
  per_host = B // jax.process_count()
  losses = []
  compiled = None
  for i in range(2):
    full = fake.random_batch(H, W, B, seed=i)
    local = {k: v[process_id * per_host:(process_id + 1) * per_host] for k, v in full.items()}
    batch = {k: jax.make_array_from_process_local_data(sharded, v) for k, v in local.items()}
    if compiled is None:
      compiled = step.lower(state, batch).compile()
      training.host_barrier("compiled")
    state, metrics = compiled(state, batch)
    losses.append(float(metrics["loss"]))
  # The state is replicated: every process holds the full parameters.
  params = jax.tree_util.tree_map(lambda x: np.asarray(x.addressable_data(0)), state.params)
  print(f"process {process_id}: losses {losses}", flush=True)
  if process_id == 0:
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    named = {"param:" + jax.tree_util.keystr(path): np.asarray(x) for path, x in flat}
    np.savez(out, losses=np.array(losses), **named)
  if num_processes > 1:
    jax.distributed.shutdown()


if __name__ == "__main__":
  main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
