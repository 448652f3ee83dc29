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

Output: JSON with seconds per step (median over ``--steps`` after two
untimed steps), every step time, process CPU seconds per step, the thread
count and the torch version.

``--alternate`` also builds our fused step (``benchmark.py``'s setting: the
``ResNet18_KITTI_MR`` config at the same size, IFRNet-L, affine on) in the same
process and alternates the two one step at a time, swapping the order every
round, so that a machine whose speed drifts affects both alike; it adds our
times and the per-round ratio ours/official to the JSON. This needs JAX and
this package importable next to torch and torchvision.
"""

import argparse
import importlib
import json
import math
import os
import sys
import time
import types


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


def import_official_trainer(repo: str, config: str, shims: list):
  """Imports the official ``train`` module with ``options`` parsed from ``config``."""
  repo = os.path.abspath(repo)
  if not os.path.isfile(os.path.join(repo, "train.py")) or not os.path.isdir(
      os.path.join(repo, "networks")):
    raise SystemExit(f"error: {repo} does not look like a Mono-ViFI checkout (no train.py)")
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


def build_trainer(train, nets, height: int, width: int, batch_size: int, seed: int):
  """A ``train.Trainer`` with the networks, optimiser and loss layers of ``__init__``."""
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
  tr.opt, tr.device, tr.models = opt, torch.device("cpu"), models
  tr.num_pose_frames, tr.use_pose_net = 2, True
  # The same parameter list as __init__ (the shared encoder appears twice: notes G1).
  tr.parameters_to_train = [p for k in models for p in models[k].parameters()]
  tr.model_vfi_train = nets["IFRNet"].IFRNet(scale="large").eval()
  tr.model_optimizer = torch.optim.AdamW(tr.parameters_to_train, lr=opt.learning_rate,
                                         betas=(opt.beta1, opt.beta2),
                                         weight_decay=opt.weight_decay)
  tr.ssim = train.SSIM()
  tr.backproject_depth = train.BackprojectDepth(batch_size, height, width)
  tr.project_3d = train.Project3D(batch_size, height, width)
  for m in models.values():
    m.train()
  return tr


def random_inputs(height: int, width: int, batch_size: int, seed: int):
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
  return inputs


def our_step(height: int, width: int, batch_size: int):
  """Our compiled train step at ``benchmark.py``'s setting, as a no-argument callable."""
  # pylint: disable=import-outside-toplevel
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  if root not in sys.path:
    sys.path.insert(0, root)
  import jax
  import benchmark
  from configs import depth as depth_configs
  config = depth_configs.get_config("ResNet18_KITTI_MR")
  with config.unlocked():
    config.height, config.width, config.batch_size = height, width, batch_size
  compiled, state, batch, _ = benchmark.compile_step(config)
  holder = [state]

  def run():
    holder[0], metrics = compiled(holder[0], batch)
    jax.block_until_ready(metrics)

  return run


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--official_repo", required=True, help="a checkout of LiuJF1226/Mono-ViFI")
  parser.add_argument("--config", default="configs/resnet18/ResNet18_KITTI_MR.txt",
                      help="official config file, relative to the checkout")
  parser.add_argument("--height", type=int, default=96)
  parser.add_argument("--width", type=int, default=320)
  parser.add_argument("--batch_size", type=int, default=2)
  parser.add_argument("--steps", type=int, default=5, help="timed steps after two untimed ones")
  parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--alternate", action="store_true",
                      help="alternate with our jitted step in this process (needs JAX)")
  parser.add_argument("--output", default="", help="write the results here as JSON")
  args = parser.parse_args(argv)

  import numpy as np  # pylint: disable=import-outside-toplevel
  import torch  # pylint: disable=import-outside-toplevel
  from torch import nn  # pylint: disable=import-outside-toplevel
  if args.threads:
    torch.set_num_threads(args.threads)
  shims = []
  train, nets = import_official_trainer(args.official_repo, args.config, shims)
  tr = build_trainer(train, nets, args.height, args.width, args.batch_size, args.seed)
  inputs = random_inputs(args.height, args.width, args.batch_size, args.seed)

  def step():
    _, losses = tr.process_batch(dict(inputs))
    tr.model_optimizer.zero_grad()
    losses["loss"].backward()
    for group in tr.model_optimizer.param_groups:
      nn.utils.clip_grad_norm_(group["params"], max_norm=5.0)
    tr.model_optimizer.step()
    return float(losses["loss"])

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
    line = f"step {i + 1}/{args.steps}: official {walls[-1]:.3f} s"
    if ours:
      line += f", ours {our_walls[-1]:.3f} s"
    print(line, file=sys.stderr, flush=True)
  sec = float(np.median(walls))
  result = {
      "implementation": "official PyTorch (train.Trainer.process_batch + backward + clip + AdamW)",
      "config": args.config, "height": args.height, "width": args.width,
      "batch_size": args.batch_size, "vfi_size": "large", "backbone": "ResNet18",
      "device_kind": "cpu", "torch": torch.__version__, "threads": torch.get_num_threads(),
      "sec_per_step": round(sec, 4), "samples_per_sec": round(args.batch_size / sec, 3),
      "step_times": [round(t, 4) for t in walls],
      "cpu_sec_per_step": round(float(np.median(cpus)), 4), "loss": loss, "shims": shims,
  }
  if ours:
    result["ours_sec_per_step"] = round(float(np.median(our_walls)), 4)
    result["ours_step_times"] = [round(t, 4) for t in our_walls]
    result["ours_over_official"] = round(float(np.median(np.array(our_walls) / np.array(walls))), 4)
  print(json.dumps(result, indent=2))
  if args.output:
    with open(args.output, "w") as f:
      json.dump(result, f, indent=2)
  return 0


if __name__ == "__main__":
  sys.exit(main())
