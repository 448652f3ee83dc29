"""The depth trainer's state, the optimiser of the official code, and the jitted train step.

One step = ``compute_losses`` for the three targets, its gradient, the
official gradient clipping and AdamW update, all in one XLA program. The
pieces shared with the IFRNet pre-training (AdamW, the clip norm and
coefficient, the mesh and shardings) are ``training``'s; this module composes
them into the official update.

The official optimiser sees every depth-encoder parameter twice, because the
shared encoder is registered both as ``encoder`` and as ``encoder_mf``
(docs/conventions.md §2). With ``encoder_double_update=True`` (the default) this is
reproduced exactly: the encoder's squared gradient norm counts twice in the clip
norm, its gradient is multiplied by the clip coefficient twice, and AdamW
updates it twice per step with the same gradient (weight decay twice, moments
updated twice, step counts 2k−1 and 2k). ``False`` gives the textbook single
update.
"""

import functools
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import flax
import jax
import jax.numpy as jnp
import optax

from mono_vifi_jax import mono_vifi, training, xla_options

Array = jax.Array


@flax.struct.dataclass
class TrainState:
  """Everything that changes during training (a pytree; checkpointed whole).

  Attributes:
    step: number of optimiser steps taken.
    params: ``{name: params}`` of the trained networks (``mono_vifi.TRAINED``).
    batch_stats: ``{"encoder": ..., "pose_encoder": ...}`` BatchNorm statistics.
    opt_state: ``{"encoder": ..., "rest": ...}`` AdamW states (the encoder has
      its own, since it may be updated twice per step).
    vfi: the frozen interpolator's variables (never updated).
    rng: the base PRNG key; step keys are ``fold_in(rng, step)``.
  """
  step: Array
  params: Dict[str, Any]
  batch_stats: Dict[str, Any]
  opt_state: Dict[str, Any]
  vfi: Dict[str, Any]
  rng: Array


def make_optimizer(lr: float = 1e-4, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8,
                   weight_decay: float = 1e-2) -> optax.GradientTransformation:
  """``torch.optim.AdamW`` (``training.adamw``) with the learning rate injectable.

  The rate is set from the global step by the train step, so a second encoder
  update per step does not advance the schedule.
  """
  return training.adamw(lr, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay, injectable=True)


def step_decay_schedule(lr: float, steps_per_epoch: int, decay_epochs: Sequence[int],
                        gamma: float = 0.1) -> Callable[[Array], Array]:
  """``MultiStepLR`` stepped once per epoch: ``lr·gamma^(#milestones ≤ epoch)``."""
  milestones = jnp.asarray(sorted(decay_epochs) or [10 ** 9], jnp.int32)

  def schedule(step):
    epoch = step // max(steps_per_epoch, 1)
    return lr * gamma ** jnp.sum(epoch >= milestones).astype(jnp.float32)

  return schedule


def split_params(params: Mapping[str, Any]) -> Tuple[Any, Dict[str, Any]]:
  """(encoder params, the other trained networks' params)."""
  return params["encoder"], {k: v for k, v in params.items() if k != "encoder"}


def create_train_state(variables: Mapping[str, Mapping[str, Any]], rng: Array,
                       tx: optax.GradientTransformation) -> TrainState:
  """A step-0 state from ``{name: variables}`` (e.g. ``Networks.init`` or converted weights)."""
  params = {k: variables[k]["params"] for k in mono_vifi.TRAINED}
  batch_stats = {k: variables[k]["batch_stats"] for k in mono_vifi.WITH_BATCH_STATS}
  enc, rest = split_params(params)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=batch_stats,
                    opt_state={"encoder": tx.init(enc), "rest": tx.init(rest)},
                    vfi=dict(variables["vfi"]), rng=rng)


def train_step(state: TrainState, batch: Mapping[str, Array], *, nets: mono_vifi.Networks,
               tx: optax.GradientTransformation, schedule: Callable[[Array], Array],
               clip_norm: float = 5.0, encoder_double_update: bool = True, lamda: float = 0.2,
               use_affine: bool = True, objective: Callable = mono_vifi.compute_losses,
               smoothness_weight: float = 1e-3,
               lr_scales: Optional[Mapping[str, float]] = None,
               objective_options: Optional[Mapping[str, Any]] = None,
               data_shards: int = 1) -> Tuple[TrainState, Dict[str, Array]]:
  """One optimiser step. Pure; bind the keyword arguments and ``jax.jit`` it.

  ``objective`` is the loss: ``mono_vifi.compute_losses`` (the official one) or
  any function of its signature and outputs, such as
  ``mono_vifi.monocular_losses`` (the warm-up). With ``encoder_double_update``
  the shared encoder is updated twice, as the official optimiser, whose
  parameter list holds it twice, does under the Mono-ViFI objective; callers
  that optimise the monocular objective (one encoder, as monodepth2) pass
  False. ``lr_scales`` maps the name of a
  non-encoder network (``"depth"``, ``"pose"``, ...) to a multiplier of its
  AdamW update, weight decay included, i.e. of its learning rate (the demo's
  warm-up uses it for the depth decoder; not official). ``data_shards`` is the
  number of devices the batch is sharded over (``jit_train_step`` sets it from
  its mesh): the networks then run data-parallel (``mono_vifi.map_calls``).
  ``objective_options`` are further keyword arguments of the objective (e.g.
  ``compute_losses``' ``virtual_targets`` and ``multi_frame``).

  Returns:
    ``(new_state, metrics)`` with every loss term by name, ``grad_norm`` (the
    clip norm as the reference computes it), ``param_norm``, ``update_norm``
    and ``learning_rate``.
  """
  rng = jax.random.fold_in(state.rng, state.step)

  def loss_fn(params):
    loss, (new_stats, terms, _) = objective(
        params, state.batch_stats, state.vfi, batch, rng, nets=nets, lamda=lamda,
        use_affine=use_affine, smoothness_weight=smoothness_weight, train=True,
        data_shards=data_shards, **(objective_options or {}))
    return loss, (new_stats, terms)

  grads, (new_stats, terms) = jax.grad(loss_fn, has_aux=True)(state.params)
  copies = 2 if encoder_double_update else 1
  new_params, opt_state, norms = apply_gradients(
      state, grads, tx=tx, schedule=schedule, clip_norm=clip_norm, encoder_copies=copies,
      lr_scales=lr_scales, backbone=getattr(nets, "backbone", None))
  metrics = dict(terms)
  metrics.update(norms)
  new_state = state.replace(step=state.step + 1, params=new_params, batch_stats=new_stats,
                            opt_state=opt_state)
  return new_state, metrics


def apply_gradients(state: TrainState, grads: Mapping[str, Any], *,
                    tx: optax.GradientTransformation, schedule: Callable[[Array], Array],
                    clip_norm: float = 5.0, encoder_copies: int = 2,
                    lr_scales: Optional[Mapping[str, float]] = None, backbone=None):
  """The official optimiser step on the gradients: ``clip_grad_norm_`` then ``AdamW.step``.

  The official parameter list holds the shared encoder ``encoder_copies``
  times (docs/conventions.md §2), so the clip norm counts its gradient that many
  times, the in-place clip scales it that many times, and AdamW updates it
  that many times (its moments and step count advancing each time).

  Returns:
    ``(new_params, new_opt_state, norms)`` with ``grad_norm`` (the clip norm as
    the reference computes it), ``param_norm``, ``update_norm`` and
    ``learning_rate``.
  """
  g_enc, g_rest = split_params(grads)
  # clip_grad_norm_ over the parameter list, in which the encoder appears `encoder_copies` times.
  grad_norm = jnp.sqrt(encoder_copies * training.sq_norm(g_enc) + training.sq_norm(g_rest))
  coef = training.clip_coefficient(grad_norm, clip_norm)
  g_enc = jax.tree_util.tree_map(lambda g: g * coef ** encoder_copies, g_enc)
  g_rest = jax.tree_util.tree_map(lambda g: g * coef, g_rest)

  lr = schedule(state.step)
  p_enc, p_rest = split_params(state.params)
  opt_rest = training.set_learning_rate(state.opt_state["rest"], lr)
  upd_rest, opt_rest = tx.update(g_rest, opt_rest, p_rest)
  for name, scale in (lr_scales or {}).items():  # a per-network learning-rate multiplier
    upd_rest[name] = jax.tree_util.tree_map(lambda u, s=scale: u * s, upd_rest[name])
  new_rest = optax.apply_updates(p_rest, upd_rest)
  opt_enc = training.set_learning_rate(state.opt_state["encoder"], lr)
  # Parameters the encoder's forward never reads (Lite-Mono's unused norms) have
  # no gradient in PyTorch, so AdamW skips them: no update, no weight decay.
  trainable = backbone.trainable_mask(p_enc) if backbone is not None and backbone.unused_params \
      else None
  new_enc = p_enc
  for _ in range(encoder_copies):
    upd_enc, opt_enc = tx.update(g_enc, opt_enc, new_enc)
    if trainable is not None:
      upd_enc = jax.tree_util.tree_map(lambda u, keep: u if keep else jnp.zeros_like(u),
                                       upd_enc, trainable)
    new_enc = optax.apply_updates(new_enc, upd_enc)

  new_params = dict(new_rest, encoder=new_enc)
  update_norm = jnp.sqrt(
      training.sq_norm(jax.tree_util.tree_map(jnp.subtract, new_params, state.params)))
  norms = dict(grad_norm=grad_norm, param_norm=jnp.sqrt(training.sq_norm(new_params)),
               update_norm=update_norm, learning_rate=lr)
  return new_params, {"encoder": opt_enc, "rest": opt_rest}, norms


def jit_train_step(mesh: Optional[jax.sharding.Mesh] = None, **kwargs):
  """``train_step`` bound to ``kwargs`` and jitted, data-parallel over ``mesh``.

  With a mesh, the batch is sharded along its first axis over the mesh's
  ``"data"`` axis and the state is replicated; the state is donated. BatchNorm
  statistics are then those of the global batch (SyncBatchNorm semantics), and
  every device runs the networks on its own part of the batch only
  (``data_shards``, ``mono_vifi.map_calls``).
  """
  if mesh is None:
    return xla_options.jit(functools.partial(train_step, **kwargs), donate_argnums=(0,),
                           training=True)
  kwargs.setdefault("data_shards", mesh.shape["data"])
  fn = functools.partial(train_step, **kwargs)
  replicated, sharded = training.replicated(mesh), training.batch_sharded(mesh)
  return xla_options.jit(fn, training=True, in_shardings=(replicated, sharded),
                         out_shardings=(replicated, replicated), donate_argnums=(0,))
