"""Times the official Mono-ViFI PyTorch train step, for comparison with benchmark.py.

  python experiments/benchmark_official.py --official_repo /path/to/Mono-ViFI \
      --height 96 --width 320 --batch_size 2 --steps 5 --output official.json

A benchmark, not a test; nothing of the official code is copied here. The
official ``train.py`` is imported from the checkout and its own
``Trainer.process_batch`` runs unchanged, followed by what its ``run_epoch``
does per step: ``zero_grad``, ``backward``, ``clip_grad_norm_(5)`` per
parameter group and ``AdamW.step``. The trainer is assembled without its data
pipeline (``Trainer.__init__`` reads KITTI split files and weights): the same
networks as ``__init__`` builds for ``--config`` (ResNet18 depth encoder and
decoder, a second decoder for the multi-frame branch with the shared encoder,
the fusion module, the ResNet18 pose network, IFRNet large in eval mode as
the teacher), randomly initialised, on the CPU. The batch is random images
with a valid affine box, like ``benchmark.py``'s; timings do not depend on
the values.

It needs the official code's own dependencies: torch, torchvision and
configargparse (``options.py`` is parsed as the official code parses it).
Modules the step does not touch are stubbed when missing, each listed in the
output: ``thop`` (a profiling import of ``utils.py``),
``torch.utils.tensorboard``, the ``datasets`` package (data loading), and
``networks/__init__.py`` (it imports Lite-Mono and D-HRNet, which need
timm/yacs). A CUDA build of torchvision next to a CPU-only torch fails on
import while registering its compiled operators (``torchvision::nms``), which
this step never uses; that registration is then skipped and the shim listed.

By default each side runs in its own process (``--side both``), in the order
official, ours, official, ours ... for ``--rounds`` rounds: our side is
``experiments/benchmark.py`` at the same setting (the ``ResNet18_KITTI_MR``
config, IFRNet-L, affine on), the official side this script with
``--side official``. Two implementations in one process slow each other
(3–13% measured), so only separate processes give the standalone ratio. The
summary holds each side's per-process medians, their median, the ratio
official / ours, and each process's peak RSS (the official one after its
steps; ours includes XLA's compiler, which on the CPU peaks during compile).

``--mode single`` and ``--mode multi`` time inference instead, batch 1 under
``torch.no_grad()`` in eval mode: the single-frame model (encoder and
decoder) and the multi-frame one as ``evaluate_depth_mf.py`` runs it (IFRNet-S
flows of (−1, +1), the encoder on each of the three frames, the fusion
module, the decoder), against ``benchmark.py --mode single|multi``.

Output (``--side official``): JSON with seconds per step (median over
``--steps`` after two untimed steps), every step time, process CPU seconds
per step, the peak RSS, the thread count and the torch version.

``--alternate`` (train step only) instead builds our fused step in the same
process and alternates the two one step at a time, swapping the order every
round, so that a machine whose speed drifts affects both alike; it adds our
times and the per-round ratio ours/official to the JSON. This needs JAX and
this package importable next to torch and torchvision.
"""

import importlib
import json
import math
import os
import sys
import time
import types

from absl import flags

from mono_vifi_jax import cli


def _stub(name: str, shims: list, why: str, **attrs) -> None:
  module = types.ModuleType(name)
  module.__dict__.update(attrs)
  sys.modules[name] = module
  shims.append(f"{name}: stubbed ({why})")


def _import_torchvision(shims: list) -> None:
  try:
    importlib.import_module("torchvision")
    return
  except ImportError as e:
    if "torchvision" in str(e) and "_C" not in str(e):
      raise SystemExit("error: torchvision is not installed; the official train.py needs it "
                       "(transforms.functional.rotate in the affine branch)") from e
    error = e
  except RuntimeError as e:  # CUDA torchvision wheel on a CPU torch: operator registration
    error = e
  for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
    del sys.modules[name]
  _stub("torchvision._meta_registrations", shims,
        f"torchvision's compiled operators did not load ({str(error).splitlines()[0][:80]}); "
        "the step uses none of them")
  importlib.import_module("torchvision")


def check_checkout(repo: str) -> str:
  """The absolute path of ``repo``; exits naming it unless it looks like a Mono-ViFI checkout."""
  repo = os.path.abspath(repo)
  if not os.path.isfile(os.path.join(repo, "train.py")) or not os.path.isdir(
      os.path.join(repo, "networks")):
    raise SystemExit(f"error: {repo} does not look like a Mono-ViFI checkout (no train.py)")
  return repo


def import_official_trainer(repo: str, config: str, shims: list):
  """Imports the official ``train`` module with ``options`` parsed from ``config``."""
  repo = check_checkout(repo)
  cfg_path = os.path.join(repo, config)
  if not os.path.isfile(cfg_path):
    raise SystemExit(f"error: no config file {cfg_path}")
  try:
    importlib.import_module("configargparse")
  except ImportError as e:
    raise SystemExit("error: the official options.py needs configargparse "
                     "(pip install configargparse)") from e
  _import_torchvision(shims)
  try:
    importlib.import_module("thop")
  except ImportError:
    _stub("thop", shims, "not installed; only utils.py's FLOP counter uses it",
          profile=None, clever_format=None)
  try:
    importlib.import_module("torch.utils.tensorboard")
  except ImportError:
    _stub("torch.utils.tensorboard", shims, "tensorboard is not installed; logging only",
          SummaryWriter=None)
  _stub("datasets", shims, "the data pipeline; a synthetic batch is fed")
  pkg = types.ModuleType("networks")
  pkg.__path__ = [os.path.join(repo, "networks")]
  sys.modules["networks"] = pkg
  shims.append("networks/__init__.py: bypassed (it imports Lite-Mono and D-HRNet, which need "
               "timm/yacs); monodepth2, posenet, IFRNet and fusion_module are imported directly")
  sys.path.insert(0, repo)
  argv, cwd = sys.argv, os.getcwd()
  try:
    sys.argv = ["train.py", "-c", cfg_path]
    os.chdir(repo)
    train = importlib.import_module("train")
  finally:
    sys.argv = argv
    os.chdir(cwd)
  nets = {n: importlib.import_module(f"networks.{n}")
          for n in ("monodepth2", "posenet", "IFRNet", "fusion_module")}
  return train, nets


def build_trainer(train, nets, height: int, width: int, batch_size: int, seed: int,
                  device: str = "cpu"):
  """A ``train.Trainer`` with the networks, optimiser and loss layers of ``__init__``,
  on the torch ``device``."""
  import copy  # pylint: disable=import-outside-toplevel
  import torch  # pylint: disable=import-outside-toplevel

  opt = train.opts
  if opt.backbone != "ResNet18" or opt.fuse_model_type != "shared_encoder":
    raise SystemExit(f"error: only the ResNet18 shared-encoder configs are benchmarked "
                     f"(got backbone={opt.backbone}, fuse_model_type={opt.fuse_model_type})")
  opt.height, opt.width, opt.batch_size = height, width, batch_size
  torch.manual_seed(seed)
  md2, pose = nets["monodepth2"], nets["posenet"]
  models = {"encoder": md2.DepthEncoder(18, False)}
  models["depth"] = md2.DepthDecoder(models["encoder"].num_ch_enc, range(opt.num_scales))
  models["encoder_mf"] = models["encoder"]
  models["depth_mf"] = copy.deepcopy(models["depth"])
  models["fusion_module"] = nets["fusion_module"].FusionModule(opt, models["encoder"].num_ch_enc)
  models["pose_encoder"] = pose.ResnetEncoder(opt.num_layers, False, num_input_images=2)
  models["pose"] = pose.PoseDecoder(models["pose_encoder"].num_ch_enc, num_input_features=1,
                                    num_frames_to_predict_for=2)
  tr = train.Trainer.__new__(train.Trainer)
  for m in models.values():
    m.to(device)
  tr.opt, tr.device, tr.models = opt, torch.device(device), models
  tr.num_pose_frames, tr.use_pose_net = 2, True
  # The same parameter list as __init__ (the shared encoder appears twice: docs/conventions.md §2).
  tr.parameters_to_train = [p for k in models for p in models[k].parameters()]
  tr.model_vfi_train = nets["IFRNet"].IFRNet(scale="large").eval().to(device)
  tr.model_optimizer = torch.optim.AdamW(tr.parameters_to_train, lr=opt.learning_rate,
                                         betas=(opt.beta1, opt.beta2),
                                         weight_decay=opt.weight_decay)
  tr.ssim = train.SSIM().to(device)
  tr.backproject_depth = train.BackprojectDepth(batch_size, height, width).to(device)
  tr.project_3d = train.Project3D(batch_size, height, width).to(device)
  for m in models.values():
    m.train()
  return tr


def random_inputs(height: int, width: int, batch_size: int, seed: int, device: str = "cpu"):
  """The official batch dict: random frames, KITTI-like K, a 5° affine view of a 0.8 crop."""
  import torch  # pylint: disable=import-outside-toplevel
  g = torch.Generator().manual_seed(seed)
  h, w, b = height, width, batch_size
  inputs = {}
  for kind in ("color", "color_aug", "color_affine"):
    for k in (-1, 0, 1):
      inputs[(kind, k, 0)] = torch.rand(b, 3, h, w, generator=g)
  inputs[("color_affine_aug", 0, 0)] = torch.rand(b, 3, h, w, generator=g)
  k4 = torch.tensor([[0.58 * w, 0, 0.5 * w, 0], [0, 1.92 * h, 0.5 * h, 0], [0, 0, 1, 0],
                     [0, 0, 0, 1]])
  inputs[("K", 0)] = k4.expand(b, 4, 4).clone()
  inputs[("inv_K", 0)] = torch.linalg.inv(k4).expand(b, 4, 4).clone()
  angle = 5.0
  c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
  inputs["Rc"] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).expand(b, 3, 3).clone()
  inputs["angle"] = torch.full((b, 1), angle)
  bw, bh = int(0.8 * w), int(0.8 * h)
  x0, y0 = (w - bw) // 2, (h - bh) // 2
  inputs["box"] = torch.tensor([[x0, y0, bw, bh]] * b)
  inputs["ratio_local"] = torch.full((b, 1), 0.8)
  inputs["valid_mask_rec"] = torch.ones(b, 1, h, w)
  # The restored affine depth is zero outside the crop box: mask it out there.
  inputs["valid_mask_cons"] = torch.zeros(b, 1, h, w)
  inputs["valid_mask_cons"][:, :, y0 + 4:y0 + bh - 4, x0 + 4:x0 + bw - 4] = 1.0
  return {k: v.to(device) for k, v in inputs.items()}


def our_step(height: int, width: int, batch_size: int):
  """Our compiled train step at ``benchmark.py``'s setting, as a no-argument callable."""
  # pylint: disable=import-outside-toplevel
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  if root not in sys.path:
    sys.path.insert(0, root)
  import jax
  from mono_vifi_jax import benchmarking
  from configs import depth as depth_configs
  config = depth_configs.get_config("ResNet18_KITTI_MR")
  with config.unlocked():
    config.data.height, config.data.width, config.data.batch_size = height, width, batch_size
  compiled, state, batch, _ = benchmarking.compile_step(config)
  holder = [state]

  def run():
    holder[0], metrics = compiled(holder[0], batch)
    jax.block_until_ready(metrics)

  return run


def official_inference(tr, nets, mode: str, height: int, width: int, seed: int,
                       device: str = "cpu"):
  """The official single- or multi-frame forward pass at batch 1, as a no-argument
  callable that returns when the result is computed (on ``device``)."""
  import torch  # pylint: disable=import-outside-toplevel
  md2 = nets["monodepth2"]
  torch.manual_seed(seed)
  encoder = md2.DepthEncoder(18, False).eval().to(device)
  decoder = md2.DepthDecoder(encoder.num_ch_enc, range(1)).eval().to(device)
  g = torch.Generator().manual_seed(seed)
  imgs = [torch.rand(1, 3, height, width, generator=g).to(device) for _ in range(3)]
  sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
  if mode == "single":
    def run():
      with torch.no_grad():
        out = decoder(encoder(imgs[1]))[("disp", 0)]
      sync()
      return out
    return run
  fusion = nets["fusion_module"].FusionModule(tr.opt, encoder.num_ch_enc).eval().to(device)
  vfi = nets["IFRNet"].IFRNet(scale="small").eval().to(device)
  embt = torch.full((1, 1, 1, 1), 0.5).to(device)

  def run_multi():
    with torch.no_grad():
      flow_prev, flow_next, mask = vfi(imgs[0], imgs[2], embt, onlyFlow=True)
      feats = [encoder(imgs[0]), encoder(imgs[1]), encoder(imgs[2])]
      out = decoder(fusion(feats, [flow_prev, flow_next], mask))[("disp", 0)]
    sync()
    return out
  return run_multi


# torch op name fragment -> family, first match wins (self CPU time of each op).
_TORCH_FAMILIES = (
    ("convolution (backward)", ("convolution_backward", "ConvolutionBackward")),
    ("convolution (forward)", ("convolution", "conv2d", "mkldnn_conv")),
    ("batch norm", ("batch_norm",)),
    ("grid sample (bilinear warp)", ("grid_sampler",)),
    ("upsample / interpolate", ("upsample",)),
    ("pooling", ("pool",)),
    ("pad / cat / copy", ("pad", "cat", "copy", "clone", "contiguous", "stack", "index", "slice")),
    ("optimizer (AdamW, clip)", ("_foreach", "adamw", "addcdiv", "addcmul", "lerp", "norm")),
    ("transcendental", ("exp", "log", "sigmoid", "tanh", "elu", "sin", "cos", "sqrt", "pow")),
)


def profile_official(run, steps: int) -> dict:
  """Self CPU milliseconds per call of ``run`` under ``torch.profiler``, by op and by family."""
  import collections  # pylint: disable=import-outside-toplevel
  from torch import profiler  # pylint: disable=import-outside-toplevel
  with profiler.profile(activities=[profiler.ProfilerActivity.CPU]) as prof:
    for _ in range(steps):
      run()
  by_op, by_family = collections.Counter(), collections.Counter()
  for evt in prof.key_averages():
    ms = evt.self_cpu_time_total / 1e3 / steps
    by_op[evt.key] += ms
    low = evt.key.lower()
    fam = next((f for f, keys in _TORCH_FAMILIES if any(k.lower() in low for k in keys)),
               "elementwise and other")
    by_family[fam] += ms
  return {"by_family": dict(by_family.most_common()), "top_ops": dict(by_op.most_common(25))}


def peak_rss_bytes() -> int:
  import resource  # pylint: disable=import-outside-toplevel
  return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def run_official(args) -> dict:
  """This process times the official side (``--side official``)."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  import torch  # pylint: disable=import-outside-toplevel
  from torch import nn  # pylint: disable=import-outside-toplevel
  if args.threads:
    torch.set_num_threads(args.threads)
  shims = []
  train, nets = import_official_trainer(args.official_repo, args.config, shims)
  if args.torch_device.startswith("cuda") and not torch.cuda.is_available():
    raise SystemExit(f"error: --torch_device {args.torch_device}: this torch has no CUDA")
  tr = build_trainer(train, nets, args.height, args.width, args.batch_size, args.seed,
                     args.torch_device)
  inputs = random_inputs(args.height, args.width, args.batch_size, args.seed, args.torch_device)
  loss = None

  def step():
    _, losses = tr.process_batch(dict(inputs))
    tr.model_optimizer.zero_grad()
    losses["loss"].backward()
    for group in tr.model_optimizer.param_groups:
      nn.utils.clip_grad_norm_(group["params"], max_norm=5.0)
    tr.model_optimizer.step()
    return float(losses["loss"])

  if args.mode != "step":
    step = official_inference(tr, nets, args.mode, args.height, args.width, args.seed,
                              args.torch_device)
  ours = our_step(args.height, args.width, args.batch_size) if args.alternate else None
  for _ in range(2):
    step()
    if ours:
      ours()
  walls, cpus, our_walls = [], [], []
  for i in range(args.steps):
    order = ("official", "ours") if i % 2 == 0 else ("ours", "official")
    for who in order if ours else ("official",):
      t0, c0 = time.time(), time.process_time()
      if who == "official":
        loss = step()
        walls.append(time.time() - t0)
        cpus.append(time.process_time() - c0)
      else:
        ours()
        our_walls.append(time.time() - t0)
    line = f"{args.mode} {i + 1}/{args.steps}: official {walls[-1]:.3f} s"
    if ours:
      line += f", ours {our_walls[-1]:.3f} s"
    print(line, file=sys.stderr, flush=True)
  sec = float(np.median(walls))
  what = {"step": "train.Trainer.process_batch + backward + clip + AdamW",
          "single": "DepthDecoder(DepthEncoder(frame)), batch 1, no_grad",
          "multi": "IFRNet-S flows + 3 encoder calls + FusionModule + decoder, batch 1, no_grad"}
  result = {
      "implementation": f"official PyTorch ({what[args.mode]})", "mode": args.mode,
      "config": args.config, "height": args.height, "width": args.width,
      "batch_size": args.batch_size if args.mode == "step" else 1,
      "vfi_size": "large" if args.mode == "step" else ("small" if args.mode == "multi" else None),
      "backbone": "ResNet18", "device_kind": (torch.cuda.get_device_name(args.torch_device)
                                              if args.torch_device.startswith("cuda") else "cpu"),
      "torch": torch.__version__,
      "threads": torch.get_num_threads(), "sec_per_step": round(sec, 4),
      "samples_per_sec": round((args.batch_size if args.mode == "step" else 1) / sec, 3),
      "step_times": [round(t, 4) for t in walls],
      "cpu_sec_per_step": round(float(np.median(cpus)), 4), "shims": shims,
  }
  if args.torch_device.startswith("cuda"):
    result.update(peak_memory_bytes=int(torch.cuda.max_memory_allocated(args.torch_device)),
                  peak_memory_kind="torch.cuda.max_memory_allocated")
  else:
    result.update(peak_memory_bytes=peak_rss_bytes(), peak_memory_kind="host peak RSS")
  if args.mode == "step":
    result["loss"] = loss
  if args.profile:
    result["profile_ms_per_call"] = profile_official(step, args.profile)
    total = sum(result["profile_ms_per_call"]["by_family"].values())
    print(f"\nofficial {args.mode}, self CPU ms per call (torch.profiler, {args.profile} calls)",
          file=sys.stderr)
    for fam, ms in result["profile_ms_per_call"]["by_family"].items():
      print(f"| {fam} | {ms:.1f} | {100 * ms / total:.1f}% |", file=sys.stderr)
  if ours:
    result["ours_sec_per_step"] = round(float(np.median(our_walls)), 4)
    result["ours_step_times"] = [round(t, 4) for t in our_walls]
    result["ours_over_official"] = round(float(np.median(np.array(our_walls) / np.array(walls))), 4)
  return result


def _child(cmd, what: str) -> dict:
  """Runs one benchmark process and returns its JSON output."""
  import subprocess  # pylint: disable=import-outside-toplevel
  import tempfile  # pylint: disable=import-outside-toplevel
  with tempfile.TemporaryDirectory() as tmp:
    out = os.path.join(tmp, "result.json")
    proc = subprocess.run(cmd + ["--output", out], stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True, check=False)
    if proc.returncode != 0 or not os.path.isfile(out):
      tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
      raise SystemExit(
          f"error: the {what} benchmark process failed (exit {proc.returncode}):\n{tail}")
    with open(out) as f:
      return json.load(f)


def run_both(args) -> dict:
  """Separate processes, interleaved: official, ours, official, ours, ..."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  here = os.path.dirname(os.path.abspath(__file__))
  official_cmd = [sys.executable, os.path.abspath(__file__), "--side", "official",
                  "--official_repo", args.official_repo, "--config", args.config,
                  "--mode", args.mode, "--height", str(args.height), "--width", str(args.width),
                  "--batch_size", str(args.batch_size), "--steps", str(args.steps),
                  "--threads", str(args.threads), "--seed", str(args.seed),
                  "--torch_device", args.torch_device]
  ours_cmd = [sys.executable, os.path.join(here, "benchmark.py"), "--mode", args.mode,
              f"--config.data.height={args.height}", f"--config.data.width={args.width}",
              f"--steps={args.steps}"]
  if args.mode == "step":
    ours_cmd.append(f"--config.data.batch_size={args.batch_size}")
  runs = {"official": [], "ours": []}
  for r in range(args.rounds):
    for side, cmd in (("official", official_cmd), ("ours", ours_cmd)):
      res = _child(cmd, side)
      runs[side].append(res)
      print(f"round {r + 1}/{args.rounds} {side}: {res['sec_per_step']:.4f} s, peak "
            f"{res['peak_memory_bytes'] / 2**30:.2f} GiB", file=sys.stderr, flush=True)
  summary = {"mode": args.mode, "height": args.height, "width": args.width,
             "batch_size": args.batch_size if args.mode == "step" else 1, "rounds": args.rounds,
             "order": "official, ours, ... (one process each)"}
  for side, results in runs.items():
    secs = [res["sec_per_step"] for res in results]
    summary[side] = {"sec_per_step": round(float(np.median(secs)), 4), "per_process": secs,
                     "peak_memory_bytes": max(res["peak_memory_bytes"] for res in results),
                     "compile_s": [res.get("compile_s") for res in results if "compile_s" in res]}
  summary["official_over_ours"] = round(summary["official"]["sec_per_step"]
                                        / summary["ours"]["sec_per_step"], 3)
  summary["runs"] = runs
  return summary


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("official_repo", None, "a checkout of LiuJF1226/Mono-ViFI", required=True,
                      flag_values=fv)
  flags.DEFINE_string("config", "configs/resnet18/ResNet18_KITTI_MR.txt",
                      "official config file, relative to the checkout", flag_values=fv)
  flags.DEFINE_enum("mode", "step", ("step", "single", "multi"),
                    "the train step, or single-/multi-frame inference at batch 1", flag_values=fv)
  flags.DEFINE_integer("height", 96, "input height", flag_values=fv)
  flags.DEFINE_integer("width", 320, "input width", flag_values=fv)
  flags.DEFINE_integer("batch_size", 2, "train-step batch size", flag_values=fv)
  flags.DEFINE_integer("steps", 5, "timed calls per process", flag_values=fv)
  flags.DEFINE_integer("rounds", 2, "processes per side with --side both, interleaved",
                       flag_values=fv)
  flags.DEFINE_enum("side", "both", ("both", "official"),
                    "both sides in separate processes, or only the official one here",
                    flag_values=fv)
  flags.DEFINE_integer("threads", 0, "torch threads (0: torch's default)", flag_values=fv)
  flags.DEFINE_string("torch_device", "cpu",
                      "the official side's torch device (cpu, cuda, cuda:1, ...)", flag_values=fv)
  flags.DEFINE_integer("seed", 0, "seed of the weights and the batch", flag_values=fv)
  flags.DEFINE_boolean("alternate", False,
                       "alternate with our jitted step in this process (needs JAX)", flag_values=fv)
  flags.DEFINE_integer("profile", 0, "with --side official: also profile this many calls "
                       "(torch.profiler) and report self CPU time by op family", flag_values=fv)
  flags.DEFINE_string("output", "", "write the results here as JSON", flag_values=fv)


def main(argv=None) -> int:
  args = cli.parse_flags(define_flags, argv, __doc__)
  args.official_repo = check_checkout(args.official_repo)
  if args.alternate and args.mode != "step":
    raise SystemExit("error: --alternate times the train step only (--mode step)")
  if args.side == "official" or args.alternate:
    result = run_official(args)
  else:
    result = run_both(args)
  print(json.dumps(result, indent=2))
  if args.output:
    with open(args.output, "w") as f:
      json.dump(result, f, indent=2)
  return 0


if __name__ == "__main__":
  cli.run(main)
