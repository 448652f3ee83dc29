"""Which terms of the Mono-ViFI objective drive the update: per-term gradients at a checkpoint.

  python experiments/probe_terms.py --workdir runs/ablation/warmup --init multi_from_single
  python experiments/probe_terms.py --workdir runs/ablation/affine --batches 8 --sadc_mask interior

Restores a run's checkpoint (the run's ``config.json``; its latest step, or
``--step``), draws ``--batches`` training batches of the run's data
(``TrainPipeline`` of seed ``--seed``, with the affine views), and runs the full
objective (``mono_vifi.compute_losses``, training mode) on each. For every
group of terms, weighted as in the loss (SVDC and SADC by the run's
``loss.lamda``), it takes the gradient of the group alone and reports, per
network, the gradient's norm, its cosine with target t's single-frame term
(``base/sf_0``, the term every arm of the ablation optimises) and its cosine
with the sum of all groups. It also reports the SADC terms over
``valid_mask_cons`` and over ``affine.interior_mask`` and the share of the mask
that the blended rim is (docs/ablation.md, "Why the affine branch costs").

``--init multi_from_single`` starts the multi-frame model as the single-frame one
first, as the main phase of the from-scratch recipe does at its first step (so
a warm-up's checkpoint is probed as the arms start from it). The means over the
batches go to ``--output`` (default ``<workdir>/probe_terms.json``) and to the
screen as markdown tables.
"""

import json
import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # so that `configs` imports when run as a script
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402

TARGETS = ("0", "nt", "pt")
# name: (row label, terms); the consistency groups are weighted by loss.lamda.
GROUPS = {
    "sf_0": ("target t, single-frame", ["base/sf_0"]),
    "sf_virtual": ("virtual targets, single-frame", ["base/sf_nt", "base/sf_pt"]),
    "mf": ("multi-frame, three targets", [f"base/mf_{x}" for x in TARGETS]),
    "affine": ("affine views' photometric terms", [f"base/affine_{x}" for x in TARGETS]),
    "svdc": ("SVDC", [f"svdc/{x}" for x in TARGETS]),
    "sadc": ("SADC", [f"sadc/{x}" for x in TARGETS]),
}
WEIGHTED = ("svdc", "sadc")
REFERENCE = "sf_0"
# Networks reported, each a set of TRAINED names.
NETWORKS = {"encoder": ("encoder",), "depth decoder": ("depth",),
            "multi-frame decoder + fusion": ("depth_mf", "fusion_module"),
            "pose": ("pose_encoder", "pose")}


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("workdir", None, "A training run's directory (config.json, checkpoints/).",
                      flag_values=fv, required=True)
  flags.DEFINE_integer("step", 0, "Checkpoint step to probe (0: the latest).", flag_values=fv)
  flags.DEFINE_integer("batches", 6, "Training batches to average over.", flag_values=fv)
  flags.DEFINE_integer("seed", 7, "Seed of the probe's batch order and augmentation draws.",
                       flag_values=fv)
  flags.DEFINE_enum("init", "", ["", "multi_from_single"], "Start the multi-frame model as the "
                    "single-frame one before probing (as the main phase does).", flag_values=fv)
  flags.DEFINE_string("virtual_pose", "", "Override the run's loss.virtual_pose.", flag_values=fv)
  flags.DEFINE_string("sadc_mask", "", "Override the run's loss.sadc_mask.", flag_values=fv)
  flags.DEFINE_string("output", "", "JSON file (default: <workdir>/probe_terms.json).",
                      flag_values=fv)


def group_weights(names, groups, lamda: float):
  """``{group: [weight of each of names]}``: a group's terms at their weight in the loss, 0 elsewhere."""
  out = {}
  for g, (_, members) in groups.items():
    w = lamda if g in WEIGHTED else 1.0
    out[g] = [w if n in members else 0.0 for n in names]
  return out


def gradient_table(grads, networks, reference: str = REFERENCE):
  """Norms and cosines of each group's gradient, per network.

  Args:
    grads: ``{group: {trained network name: pytree}}``, one gradient per group.
    networks: ``{label: names of trained networks}``.
    reference: the group the first cosine is taken with.

  Returns:
    ``{label: {group: {"norm", "cos_reference", "cos_total"}}}``; a cosine with a
    zero vector is 0.
  """
  import numpy as np  # pylint: disable=import-outside-toplevel
  import jax  # pylint: disable=import-outside-toplevel

  def flat(tree, keys):
    leaves = [np.ravel(np.asarray(x, np.float64)) for k in keys if k in tree
              for x in jax.tree_util.tree_leaves(tree[k])]
    return np.concatenate(leaves) if leaves else np.zeros(0)

  def cos(a, b):
    d = np.linalg.norm(a) * np.linalg.norm(b)
    return float(a @ b / d) if d > 0 else 0.0

  table = {}
  for label, keys in networks.items():
    vecs = {g: flat(t, keys) for g, t in grads.items()}
    total = sum(vecs.values())
    table[label] = {g: {"norm": float(np.linalg.norm(v)), "cos_reference": cos(v, vecs[reference]),
                        "cos_total": cos(v, total)} for g, v in vecs.items()}
  return table


def mean_tables(tables):
  """The entry-wise mean of several ``gradient_table`` results."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  first = tables[0]
  return {label: {g: {k: float(np.mean([t[label][g][k] for t in tables])) for k in row}
                  for g, row in groups.items()} for label, groups in first.items()}


def format_markdown(table, groups) -> str:
  """One markdown table per network."""
  lines = []
  for label, rows in table.items():
    lines += [f"{label}:", "", "| terms | gradient norm | cos with target t's | cos with the total |",
              "|---|---:|---:|---:|"]
    for g, r in rows.items():
      lines.append(f"| {groups[g][0]} | {r['norm']:.4f} | {r['cos_reference']:.3f} | "
                   f"{r['cos_total']:.3f} |")
    lines.append("")
  return "\n".join(lines)


def probe(workdir: str, *, step: int = 0, batches: int = 6, seed: int = 7, init: str = "",
          virtual_pose: str = "", sadc_mask: str = ""):
  """The probe of the module docstring; returns the JSON-ready result."""
  # pylint: disable=import-outside-toplevel
  import jax
  import jax.numpy as jnp
  import ml_collections
  import numpy as np
  from mono_vifi_jax import affine, checkpoint as ckpt_lib, mono_vifi, trainer
  from mono_vifi_jax import train_step as ts
  from mono_vifi_jax.data import batching
  # pylint: enable=import-outside-toplevel
  workdir = os.path.abspath(workdir)
  with open(os.path.join(workdir, ckpt_lib.CONFIG_FILE)) as f:
    config = ml_collections.ConfigDict(json.load(f))
  for field, value in (("virtual_pose", virtual_pose), ("sadc_mask", sadc_mask)):
    if value:
      config.loss[field] = value
  for key, value in ckpt_lib.ADDED_FIELDS.items():  # a run older than a loss field ran its old value
    section, _, field = key.partition(".")
    if section == "loss" and field not in config.loss:
      config.loss[field] = value
  if not config.loss.use_affine:
    raise ValueError(f"{workdir}: the run has loss.use_affine=False; the probe needs the affine views")
  options = trainer.loss_options(config)
  nets = trainer.build_networks(config)
  tx = ts.make_optimizer(config.optim.lr)
  fresh = ts.create_train_state(trainer.initial_variables(config, nets, jax.random.PRNGKey(0)),
                                jax.random.PRNGKey(1), tx)
  checkpointer = ckpt_lib.Checkpointer(workdir)
  if checkpointer.latest_step() is None:
    raise FileNotFoundError(f"{workdir}: no checkpoint to probe")
  state = checkpointer.restore(fresh, step=step or None)
  checkpointer.close()
  params = mono_vifi.multi_from_single(state.params) if init else state.params
  split = trainer.open_dataset(config, workdir, config.data.train_split)
  pipe = batching.TrainPipeline(split, height=config.data.height, width=config.data.width,
                                global_batch_size=config.data.batch_size, seed=seed,
                                use_affine=True, num_workers=1)

  names = [n for _, members in GROUPS.values() for n in members]
  weights = group_weights(names, GROUPS, float(config.loss.lamda))
  kwargs = dict(nets=nets, lamda=options["lamda"], use_affine=True,
                smoothness_weight=options["smoothness_weight"], **options["objective_options"])

  @jax.jit
  def group_grad(p, w, batch, rng):
    def weighted(p):
      _, (_, terms, _) = mono_vifi.compute_losses(p, state.batch_stats, state.vfi, batch, rng,
                                                  **kwargs)
      return sum(w[i] * terms[n] for i, n in enumerate(names)), terms
    return jax.grad(weighted, has_aux=True)(p)

  run_mask = kwargs["sadc_mask"]
  other_mask = "interior" if run_mask == "official" else "official"

  @jax.jit
  def sadc_terms(p, batch, rng):  # the SADC terms over the other mask
    kw = {**kwargs, "sadc_mask": other_mask}
    _, (_, terms, _) = mono_vifi.compute_losses(p, state.batch_stats, state.vfi, batch, rng, **kw)
    return terms

  tables, sadc, rim = [], {"official": [], "interior": []}, []
  try:
    for b, batch in zip(range(batches), pipe):
      batch = {k: jnp.asarray(v) for k, v in batch.items() if k in mono_vifi.BATCH_KEYS}
      rng = jax.random.PRNGKey(b)
      grads, terms = {}, None
      for g in GROUPS:
        grads[g], terms = group_grad(params, jnp.asarray(weights[g]), batch, rng)
      tables.append(gradient_table(grads, NETWORKS))
      other_terms = sadc_terms(params, batch, rng)
      sadc[run_mask].append([float(terms[f"sadc/{x}"]) for x in TARGETS])
      sadc[other_mask].append([float(other_terms[f"sadc/{x}"]) for x in TARGETS])
      inner = affine.interior_mask(batch["valid_mask_cons"], batch["valid_mask_rec"],
                                   batch["angle"], batch["box"])
      rim.append(1.0 - float(jnp.sum(inner) / jnp.sum(batch["valid_mask_cons"])))
      print(f"batch {b + 1}/{batches}", flush=True)
  finally:
    pipe.close()
  return {"workdir": workdir, "step": int(state.step), "init": init, "batches": len(tables),
          "seed": seed, "loss": dict(config.loss), "gradients": mean_tables(tables),
          "sadc": {k: np.mean(v, axis=0).tolist() for k, v in sadc.items()},
          "rim_share_of_mask_cons": float(np.mean(rim))}


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  from absl import logging  # pylint: disable=import-outside-toplevel
  logging.set_verbosity(logging.WARNING)
  result = probe(args.workdir, step=args.step, batches=args.batches, seed=args.seed,
                 init=args.init, virtual_pose=args.virtual_pose, sadc_mask=args.sadc_mask)
  print(f"\nstep {result['step']}{' (' + result['init'] + ')' if result['init'] else ''}, "
        f"{result['batches']} batches, loss {result['loss']}\n")
  print(format_markdown(result["gradients"], GROUPS))
  print("SADC per target (0, nt, pt): official mask "
        + ", ".join(f"{v:.4f}" for v in result["sadc"]["official"]) + "; interior "
        + ", ".join(f"{v:.4f}" for v in result["sadc"]["interior"])
        + f"; the blended rim is {100 * result['rim_share_of_mask_cons']:.1f}% of valid_mask_cons")
  output = args.output or os.path.join(result["workdir"], "probe_terms.json")
  with open(output, "w") as f:
    json.dump(result, f, indent=2)
  print(f"wrote {output}", flush=True)
  return 0


if __name__ == "__main__":
  cli.run(main)
