"""The frame interpolator against averaging, on exact middle frames of the synthetic world.

  python experiments/evaluate_teacher.py --vfi_weights runs/demo/vfi/vfi_weights
  python experiments/evaluate_teacher.py --random_init --vfi_size small --height 64 --width 192

For each gap (frames between the two neighbours), it renders triplets
``(t, t + gap/2, t + gap)`` of the synthetic test worlds at the network size (or
at ``--render_size``, resized as a store's frames are for training) and
prints the PSNR of IFRNet's interpolated frame and of the neighbours' average
against the exact middle frame (``data.triplets.SyntheticMidframes``,
``vfi_training.evaluate_psnr``). Gap 2 is what a real video can score (the
teacher's training triplets); gap 1 is what Mono-ViFI asks of it (t ± ½).
The last column is what flows could give: the two neighbours warped by the
world's exact flows from the middle frame (``synthetic.render_flow``) and
averaged, IFRNet's merge with perfect flows and an even mask; then the mean
end-point error of IFRNet's two flows from the middle frame against the exact
ones, and that of zero flow (the exact flows' mean length). With ``--taus``
it also scores the interpolated frame (asked for at ½) against the exact frames
at ``t + τ·gap``: a frame that holds the scene at time ½ peaks there; a blend of
the neighbours is as close to every time in between.
"""

import json
import time

from absl import flags

from mono_vifi_jax import cli


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("vfi_weights", None,
                      "a weights directory holding 'vfi' (train_vfi.py's vfi_weights)",
                      flag_values=fv)
  flags.DEFINE_boolean("random_init", False, "a freshly initialised IFRNet instead",
                       flag_values=fv)
  flags.DEFINE_enum("vfi_size", None, ("small", "large"), "default: the weights' metadata",
                    flag_values=fv)
  flags.DEFINE_integer("height", None, "image height (default: the weights' metadata, or 64)",
                       flag_values=fv)
  flags.DEFINE_integer("width", None, "image width (default: the weights' metadata, or 192)",
                       flag_values=fv)
  flags.DEFINE_list("gaps", ["1", "2"], "comma-separated gaps, in frames between the two "
                    "neighbours (e.g. 1,2)", flag_values=fv)
  flags.DEFINE_integer("worlds", 4, "synthetic test worlds", flag_values=fv)
  flags.DEFINE_string("synthetic_family", "city", "their world: a synthetic.FAMILIES name "
                      "(docs/worlds.md)", flag_values=fv)
  flags.DEFINE_integer("frames", 24, "start frames per world", flag_values=fv)
  flags.DEFINE_string("render_size", "", "HxW to render at, then resized to the network size as "
                      "a store's frames are for training (e.g. 96x320, the 'small' store the demo "
                      "trains on); empty: render at the network size", flag_values=fv)
  flags.DEFINE_list("taus", [], "also score the interpolated frame against the exact frames at "
                    "t + tau * gap for these tau in [0, 1] (e.g. 0,0.25,0.5,0.75,1)",
                    flag_values=fv)
  flags.DEFINE_integer("batch_size", 8, "batch size", flag_values=fv)
  flags.DEFINE_string("output", None, "write the table here as JSON", flag_values=fv)


def _gaps(values):
  try:
    return [float(v) for v in values]
  except ValueError:
    raise cli.UsageError(f"--gaps {','.join(values)}: expected comma-separated numbers") from None


def _render_size(value):
  return cli.parse_size(value, "--render_size") if value else None


def exact_flow_psnr(reader, batch_size: int) -> float:
  """Mean PSNR of ``(warp(first, flow0) + warp(last, flow1)) / 2`` against the middle frame,
  with ``reader``'s exact flows (a ``SyntheticMidframes(flows=True)``)."""
  # pylint: disable=import-outside-toplevel
  import jax
  import numpy as np
  from mono_vifi_jax import vfi_training, warp
  from mono_vifi_jax.data import triplets

  @jax.jit
  def mse(img0, imgt, img1, flow0, flow1):
    blend = 0.5 * (warp.flow_warp(img0, flow0) + warp.flow_warp(img1, flow1))
    return ((blend - imgt) ** 2).mean(axis=(1, 2, 3))

  out = []
  for start in range(0, len(reader), batch_size):
    idx = range(start, min(start + batch_size, len(reader)))
    frames = np.stack([triplets.to_float(reader.triplet(t)) for t in idx])
    flows = np.stack([reader.flows(t) for t in idx])
    out.append(np.asarray(mse(frames[:, 0], frames[:, 1], frames[:, 2], flows[:, 0],
                              flows[:, 1])))
  return float(np.mean(vfi_training.psnr(np.concatenate(out))))


def flow_error(params, reader, size: str, batch_size: int):
  """``(ifrnet, zero)``: mean end-point error in pixels of IFRNet's two flows from the
  middle frame (``flow0``, ``flow1``) against ``reader``'s exact ones, and of zero flow."""
  # pylint: disable=import-outside-toplevel
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mono_vifi_jax.data import triplets
  from mono_vifi_jax.models import ifrnet
  model = ifrnet.IFRNet(size)

  @jax.jit
  def epe(params, img0, img1, flows):  # flows [B, 2, H, W, 2] -> [B] each
    embt = jnp.full((img0.shape[0], 1, 1, 1), ifrnet.EMBT, jnp.float32)
    out = model.apply({"params": params}, img0, img1, embt)
    pred = jnp.stack([out["flow0"], out["flow1"]], 1)
    norm = lambda f: jnp.mean(jnp.sqrt(jnp.sum(jnp.square(f), -1)), axis=(1, 2, 3))
    return norm(pred - flows), norm(flows)

  ours, zero = [], []
  for start in range(0, len(reader), batch_size):
    idx = range(start, min(start + batch_size, len(reader)))
    frames = np.stack([triplets.to_float(reader.triplet(t)) for t in idx])
    flows = np.stack([reader.flows(t) for t in idx])
    a, b = jax.device_get(epe(params, frames[:, 0], frames[:, 2], flows))
    ours.append(np.asarray(a))
    zero.append(np.asarray(b))
  return float(np.mean(np.concatenate(ours))), float(np.mean(np.concatenate(zero)))


def timing_psnr(params, reader, taus, size: str, batch_size: int):
  """``(ifrnet, average)``: mean PSNR, one per ``tau``, of IFRNet's frame at ½ and of the
  neighbours' average against ``reader.frame_at(t, tau)`` (a ``SyntheticMidframes``)."""
  # pylint: disable=import-outside-toplevel
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mono_vifi_jax import vfi_training
  from mono_vifi_jax.data import triplets
  from mono_vifi_jax.models import ifrnet
  model = ifrnet.IFRNet(size)

  @jax.jit
  def mse(params, img0, img1, refs):  # refs [T, B, H, W, 3] -> [T, B] each
    embt = jnp.full((img0.shape[0], 1, 1, 1), ifrnet.EMBT, jnp.float32)
    pred = model.apply({"params": params}, img0, img1, embt)["pred"]
    err = lambda x: jnp.mean(jnp.square(refs - x[None]), axis=(2, 3, 4))
    return err(pred), err(0.5 * (img0 + img1))

  ours, base = [], []
  for start in range(0, len(reader), batch_size):
    idx = range(start, min(start + batch_size, len(reader)))
    frames = np.stack([triplets.to_float(reader.triplet(t)) for t in idx])
    refs = np.stack([np.stack([triplets.to_float(reader.frame_at(t, tau)) for t in idx])
                     for tau in taus])
    a, b = jax.device_get(mse(params, frames[:, 0], frames[:, 2], refs))
    ours.append(np.asarray(a))
    base.append(np.asarray(b))
  score = lambda m: [float(v) for v in np.mean(vfi_training.psnr(np.concatenate(m, 1)), 1)]
  return score(ours), score(base)


def main(argv=None) -> dict:
  """Prints and returns ``{"rows": [{"gap", "psnr", "psnr_average_baseline", ...}], ...}``."""
  args = cli.parse_flags(define_flags, argv, __doc__)
  gaps = _gaps(args.gaps)
  taus = _gaps(args.taus)
  if any(not 0 <= tau <= 1 for tau in taus):
    raise cli.UsageError(f"--taus {','.join(args.taus)}: each tau must lie in [0, 1]")
  render_size = _render_size(args.render_size)
  # pylint: disable=import-outside-toplevel
  import jax
  from mono_vifi_jax import pretrained_io, training, vfi_training
  from mono_vifi_jax.data import synthetic, synthetic_tfds, triplets
  synthetic.family(args.synthetic_family)  # an unknown family fails before any work
  if bool(args.vfi_weights) == bool(args.random_init):
    raise ValueError("pass exactly one of --vfi_weights DIR and --random_init")
  meta = {}
  if args.vfi_weights:
    networks, meta = pretrained_io.load_pretrained(args.vfi_weights)
    if "vfi" not in networks:
      raise ValueError(f"{args.vfi_weights}: has no network 'vfi'")
    params = networks["vfi"]["params"]
  size = args.vfi_size or meta.get("vfi_size") or "small"
  if args.random_init:
    params = vfi_training.init_params(size, seed=0)
  height = args.height or int(meta.get("height", 64))
  width = args.width or int(meta.get("width", 192))
  mesh = training.make_data_mesh()
  batch = max(args.batch_size // mesh.devices.size, 1) * mesh.devices.size
  seeds = [synthetic_tfds.TEST_SEED_OFFSET + i for i in range(args.worlds)]
  rows = []
  rendered = (f", rendered at {render_size[1]}x{render_size[0]} and resized" if render_size
              else "")
  print(f"IFRNet-{size} at {width}x{height}{rendered}, {args.worlds} synthetic "
        f"{args.synthetic_family} test worlds x {args.frames} triplets per gap")
  print(f"{'gap':>5} {'IFRNet dB':>10} {'average dB':>11} {'gain dB':>8} "
        f"{'exact-flow blend dB':>20} {'flow EPE px':>12} {'zero flow px':>13}")
  for gap in gaps:
    start = time.time()
    reader = triplets.SyntheticMidframes(seeds, args.frames, gap, height, width,
                                         render_size=render_size, family=args.synthetic_family,
                                         cache=True, flows=True)  # both scores read each frame
    ev = vfi_training.evaluate_psnr(params, reader, size=size, batch_size=batch, mesh=mesh)
    row = {"gap": gap, **ev, "gain": ev["psnr"] - ev["psnr_average_baseline"],
           "psnr_exact_flow_blend": exact_flow_psnr(reader, batch),
           **dict(zip(("flow_epe", "zero_flow_epe"), flow_error(params, reader, size, batch))),
           "seconds": round(time.time() - start, 1)}
    if taus:
      row["taus"] = taus
      row["psnr_at_tau"], row["psnr_average_at_tau"] = timing_psnr(params, reader, taus, size,
                                                                  batch)
    rows.append(row)
    print(f"{gap:>5g} {ev['psnr']:>10.2f} {ev['psnr_average_baseline']:>11.2f} "
          f"{row['gain']:>+8.2f} {row['psnr_exact_flow_blend']:>20.2f} {row['flow_epe']:>12.2f} "
          f"{row['zero_flow_epe']:>13.2f}")
  for row in rows if taus else ():
    print(f"gap {row['gap']:g}, dB against the exact frame at t + tau * gap:")
    print("  tau      " + " ".join(f"{tau:>6.2f}" for tau in taus))
    print("  IFRNet   " + " ".join(f"{v:>6.2f}" for v in row["psnr_at_tau"]))
    print("  average  " + " ".join(f"{v:>6.2f}" for v in row["psnr_average_at_tau"]))
  result = {"vfi_size": size, "height": height, "width": width, "render_size": render_size,
            "family": args.synthetic_family,
            "worlds": seeds,
            "frames": args.frames, "rows": rows, "devices": jax.device_count()}
  if args.output:
    with open(args.output, "w") as f:
      json.dump(result, f, indent=2)
  return result


if __name__ == "__main__":
  cli.run(main)
