"""Numerical parity of mono_vifi_jax against the official Mono-ViFI PyTorch networks.

The official networks are imported from a checkout the user points to (nothing
of it is copied here), built with random weights (random BatchNorm statistics
and PReLU slopes too), saved as official-layout checkpoints, converted with
``python -m mono_vifi_jax.convert`` (in-process), and both sides are run on the
same random inputs. The table lists, per output, the largest absolute error and
the largest error relative to the largest reference magnitude,
``max|jax − torch| / max|torch|``. Run::

  python experiments/parity_official.py --official_repo /path/to/Mono-ViFI
  python experiments/parity_official.py --official_repo /path/to/Mono-ViFI --height 320 --width 1024

Runtime shims, each reported in the output when used:

* ``networks/__init__.py`` is bypassed (the package is registered with its
  path only), because it imports the Lite-Mono and D-HRNet files, which need
  ``timm``/``yacs``; only ``monodepth2``, ``posenet``, ``IFRNet`` and
  ``fusion_module`` are imported.
* If ``torchvision`` is not installed, a minimal ``torchvision.models`` stub
  is registered: a ResNet (BasicBlock only) written here from ``torch.nn`` with
  torchvision's attribute names and initialisation, enough for the official
  ResNet18 depth and pose encoders (no ImageNet download).

Exits with status 1 when an error exceeds ``--tol`` (relative).
"""

import copy
import importlib
import os
import subprocess
import sys
import tempfile
import time
import types
from typing import Dict, List, Sequence, Tuple

from absl import flags
import jax
import numpy as np
import torch
from torch import nn

from mono_vifi_jax import cli, convert, pretrained_io, weights
from mono_vifi_jax.models.depth_decoder import DepthDecoder
from mono_vifi_jax.models.fusion import FusionModule
from mono_vifi_jax.models import ifrnet
from mono_vifi_jax.models.ifrnet import IFRNet
from mono_vifi_jax.models.pose import PoseDecoder, PoseEncoder
from mono_vifi_jax.models.resnet import ResNetEncoder

EMBT = ifrnet.EMBT  # the interpolated frame is the temporal middle

# --------------------------------------------------------------------------- shims


def _torchvision_stub() -> types.ModuleType:
  """A ``torchvision.models`` with a BasicBlock ResNet built from ``torch.nn``.

  Attribute names (``conv1``, ``bn1``, ``relu``, ``maxpool``, ``layer1..4``,
  ``downsample.0/1``, ``avgpool``, ``fc``), ``_make_layer`` with ``inplanes``
  bookkeeping, and the initialisation (Kaiming-normal fan-out convs, unit BN)
  follow torchvision, which is what the official encoders rely on.
  """

  class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes, planes, stride=1, downsample=None):
      super().__init__()
      self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
      self.bn1 = nn.BatchNorm2d(planes)
      self.relu = nn.ReLU(inplace=True)
      self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
      self.bn2 = nn.BatchNorm2d(planes)
      self.downsample = downsample
      self.stride = stride

    def forward(self, x):
      shortcut = x if self.downsample is None else self.downsample(x)
      y = self.relu(self.bn1(self.conv1(x)))
      y = self.bn2(self.conv2(y))
      return self.relu(y + shortcut)

  class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, *args, **kwargs):
      raise NotImplementedError("the torchvision stub of parity_official.py has no Bottleneck "
                                "(ResNet50+); install torchvision for those")

  class ResNet(nn.Module):

    def __init__(self, block, layers, num_classes=1000):
      super().__init__()
      self.inplanes = 64
      self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
      self.bn1 = nn.BatchNorm2d(64)
      self.relu = nn.ReLU(inplace=True)
      self.maxpool = nn.MaxPool2d(3, 2, 1)
      self.layer1 = self._make_layer(block, 64, layers[0])
      self.layer2 = self._make_layer(block, 128, layers[1], stride=2)
      self.layer3 = self._make_layer(block, 256, layers[2], stride=2)
      self.layer4 = self._make_layer(block, 512, layers[3], stride=2)
      self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
      self.fc = nn.Linear(512 * block.expansion, num_classes)
      for m in self.modules():
        if isinstance(m, nn.Conv2d):
          nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
          nn.init.ones_(m.weight)
          nn.init.zeros_(m.bias)

    def _make_layer(self, block, planes, blocks, stride=1):
      out_ch = planes * block.expansion
      downsample = None
      if stride != 1 or self.inplanes != out_ch:
        downsample = nn.Sequential(nn.Conv2d(self.inplanes, out_ch, 1, stride, bias=False),
                                   nn.BatchNorm2d(out_ch))
      seq = [block(self.inplanes, planes, stride, downsample)]
      self.inplanes = out_ch
      seq += [block(self.inplanes, planes) for _ in range(1, blocks)]
      return nn.Sequential(*seq)

    def forward(self, x):
      x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
      x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
      return self.fc(torch.flatten(self.avgpool(x), 1))

  def resnet18(pretrained=False, **kwargs):
    if pretrained:
      raise RuntimeError("the torchvision stub cannot download ImageNet weights")
    return ResNet(BasicBlock, [2, 2, 2, 2], **kwargs)

  def resnet34(pretrained=False, **kwargs):
    if pretrained:
      raise RuntimeError("the torchvision stub cannot download ImageNet weights")
    return ResNet(BasicBlock, [3, 4, 6, 3], **kwargs)

  def _unsupported(*args, **kwargs):
    raise NotImplementedError("the torchvision stub only builds ResNet18/34")

  resnet_mod = types.ModuleType("torchvision.models.resnet")
  resnet_mod.BasicBlock, resnet_mod.Bottleneck, resnet_mod.ResNet = BasicBlock, Bottleneck, ResNet
  resnet_mod.model_urls = {}
  models = types.ModuleType("torchvision.models")
  models.ResNet, models.resnet = ResNet, resnet_mod
  models.resnet18, models.resnet34 = resnet18, resnet34
  models.resnet50 = models.resnet101 = models.resnet152 = _unsupported
  return models


def import_official(repo: str) -> Tuple[Dict[str, types.ModuleType], List[str]]:
  """Imports the official network files from ``repo``; returns (modules, shims used)."""
  repo = os.path.abspath(repo)
  if not os.path.isfile(os.path.join(repo, "networks", "IFRNet.py")):
    raise SystemExit(f"error: {repo} does not look like a Mono-ViFI checkout "
                     "(no networks/IFRNet.py)")
  shims = []
  try:
    importlib.import_module("torchvision.models")
  except ImportError:
    models = _torchvision_stub()
    tv = types.ModuleType("torchvision")
    tv.models = models
    sys.modules.update({"torchvision": tv, "torchvision.models": models,
                        "torchvision.models.resnet": models.resnet})
    shims.append("torchvision is not installed: a minimal torchvision.models stub (BasicBlock "
                 "ResNet from torch.nn with torchvision's names and init) was registered")
  sys.path.insert(0, repo)  # for the official top-level `layers` module
  pkg = types.ModuleType("networks")
  pkg.__path__ = [os.path.join(repo, "networks")]
  sys.modules["networks"] = pkg
  shims.append("networks/__init__.py was bypassed (it imports Lite-Mono/D-HRNet, which need "
               "timm/yacs); the four needed files were imported directly")
  names = ("monodepth2", "posenet", "IFRNet", "fusion_module")
  return {n: importlib.import_module(f"networks.{n}") for n in names}, shims


# --------------------------------------------------------------------------- official networks


def randomize(module: nn.Module, gen: torch.Generator) -> nn.Module:
  """Random BatchNorm affine parameters and statistics, random PReLU slopes."""
  with torch.no_grad():
    for m in module.modules():
      if isinstance(m, nn.BatchNorm2d):
        m.weight.uniform_(0.5, 1.5, generator=gen)
        m.bias.normal_(0.0, 0.1, generator=gen)
        m.running_mean.normal_(0.0, 0.1, generator=gen)
        m.running_var.uniform_(0.5, 1.5, generator=gen)
      elif isinstance(m, nn.PReLU):
        m.weight.uniform_(0.0, 0.5, generator=gen)
  return module.eval()


def amplify_flows(vfi: nn.Module, gain: float) -> None:
  """Scales the flow channels (0:4) of every IFRNet decoder's last transposed conv.

  PyTorch's default initialisation gives sub-pixel flows, which would leave
  the warps nearly untested; multi-pixel flows exercise the sampling too.
  """
  with torch.no_grad():
    for k in range(1, 5):
      up = getattr(vfi, f"decoder{k}").convblock[2]
      up.weight[:, 0:4] *= gain
      up.bias[0:4] *= gain


def build_official(mods, seed: int, flow_gain: float) -> Dict[str, nn.Module]:
  torch.manual_seed(seed)
  gen = torch.Generator().manual_seed(seed)
  md2, posenet = mods["monodepth2"], mods["posenet"]
  ifr, fus = mods["IFRNet"], mods["fusion_module"]
  encoder = md2.DepthEncoder(18, False)
  depth = md2.DepthDecoder(encoder.num_ch_enc, range(1))
  # Its own random weights, as a trained deepcopy of `depth` has.
  depth_mf = md2.DepthDecoder(encoder.num_ch_enc, range(1))
  args = types.SimpleNamespace(backbone="ResNet18")
  nets = {
      "encoder": encoder, "depth": depth, "depth_mf": depth_mf,
      "fusion_module": fus.FusionModule(args, encoder.num_ch_enc),
      "pose_encoder": posenet.ResnetEncoder(18, False, num_input_images=2),
      "vfi_large": ifr.IFRNet(scale="large"), "vfi_small": ifr.IFRNet(scale="small"),
  }
  nets["pose"] = posenet.PoseDecoder(nets["pose_encoder"].num_ch_enc, num_input_features=1,
                                     num_frames_to_predict_for=2)
  nets = {k: randomize(v, gen) for k, v in nets.items()}
  for size in ("large", "small"):
    amplify_flows(nets[f"vfi_{size}"], flow_gain)
  return nets


def save_official(nets, directory: str, height: int, width: int) -> Dict[str, str]:
  """Official-layout files: one depth checkpoint (train.py) and two VFI ones (train_vfi.py)."""
  depth_ckpt = {n: nets[n].state_dict() for n in ("encoder", "depth", "depth_mf", "fusion_module",
                                                   "pose_encoder", "pose")}
  depth_ckpt["encoder_mf"] = nets["encoder"].state_dict()  # the shared encoder, saved twice
  depth_ckpt.update(height=height, width=width, use_stereo=False)
  paths = {"depth": os.path.join(directory, "model_depth.pth")}
  torch.save(depth_ckpt, paths["depth"])
  for size in ("large", "small"):
    paths[size] = os.path.join(directory, f"IFRNet_{size[0].upper()}.pth")
    torch.save({"VFI": nets[f"vfi_{size}"].state_dict(), "height": height, "width": width,
                "vfi_scale": size}, paths[size])
  return paths


def run_converter(argv: Sequence[str]) -> Dict:
  rc = convert.main(list(argv))
  if rc:
    raise SystemExit(f"error: the converter failed on {argv[0]}")
  out = argv[argv.index("--output") + 1]
  return pretrained_io.load_pretrained(out)[0]


# --------------------------------------------------------------------------- comparison


def nchw(x: np.ndarray) -> torch.Tensor:
  return torch.from_numpy(np.ascontiguousarray(x)).permute(0, 3, 1, 2).contiguous()


def nhwc(t: torch.Tensor) -> np.ndarray:
  return t.detach().permute(0, 2, 3, 1).numpy()


class Table:
  """Rows of (network, output, mode, shape, max |ref|, max abs, max rel)."""

  def __init__(self, tol: float):
    self.rows, self.tol = [], tol

  def add(self, network: str, output: str, mode: str, got, want) -> None:
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    if got.shape != want.shape:
      raise AssertionError(f"{network}/{output}: shape {got.shape} vs reference {want.shape}")
    err = float(np.max(np.abs(got - want)))
    scale = float(np.max(np.abs(want)))
    rel = err / max(scale, 1e-12)
    self.rows.append((network, output, mode, "x".join(map(str, want.shape)), scale, err, rel))

  def render(self) -> str:
    head = ("network", "output", "mode", "shape (NHWC)", "max |torch|", "max abs err",
            "max rel err", "")
    lines = [f"| {' | '.join(head)} |", f"|{'|'.join('---' for _ in head)}|"]
    for net, out, mode, shape, scale, err, rel in self.rows:
      flag = "ok" if rel <= self.tol else "FAIL"
      lines.append(f"| {net} | {out} | {mode} | {shape} | {scale:.3g} | {err:.2e} | {rel:.2e} "
                   f"| {flag} |")
    return "\n".join(lines)

  @property
  def worst(self) -> float:
    return max(r[6] for r in self.rows)


def stats_as_torch(batch_stats) -> Dict[str, np.ndarray]:
  return weights.flax_to_torch({"batch_stats": batch_stats})


def compare_running_stats(table: Table, network: str, module: nn.Module, new_stats) -> None:
  got = stats_as_torch(new_stats)
  sd = module.state_dict()
  for leaf in ("running_mean", "running_var"):
    keys = sorted(k for k in got if k.endswith(leaf))
    table.add(network, f"updated {leaf} (all BN)", "train",
              np.concatenate([got[k].ravel() for k in keys]),
              np.concatenate([sd[k].numpy().ravel() for k in keys]))


def check_encoders(table, nets, conv, x, pair):
  enc_j, pose_enc_j = ResNetEncoder(18), PoseEncoder(18)
  for mode in ("eval", "train"):
    train = mode == "train"
    enc_t = copy.deepcopy(nets["encoder"]).train(train)
    pose_t = copy.deepcopy(nets["pose_encoder"]).train(train)
    with torch.no_grad():
      feats_t = enc_t(nchw(x))
      pose_feats_t = pose_t(nchw(pair))
      aa_t, tr_t = copy.deepcopy(nets["pose"])([pose_feats_t])
    if train:
      apply = jax.jit(lambda v, a: enc_j.apply(v, a, train=True, mutable=["batch_stats"]))
      feats_j, upd = apply(conv["encoder"], x)
      apply_p = jax.jit(lambda v, a: pose_enc_j.apply(v, a, train=True, mutable=["batch_stats"]))
      pose_feats_j, upd_p = apply_p(conv["pose_encoder"], pair)
    else:
      feats_j = jax.jit(lambda v, a: enc_j.apply(v, a, train=False))(conv["encoder"], x)
      pose_feats_j = jax.jit(lambda v, a: pose_enc_j.apply(v, a, train=False))(
          conv["pose_encoder"], pair)
    for i, (fj, ft) in enumerate(zip(feats_j, feats_t)):
      table.add("depth encoder", f"feature {i}", mode, fj, nhwc(ft))
    if train:
      compare_running_stats(table, "depth encoder", enc_t, upd["batch_stats"])
    aa_j, tr_j = jax.jit(PoseDecoder().apply)(conv["pose"], pose_feats_j)
    table.add("pose enc+dec", "axisangle", mode, aa_j, aa_t[:, :, 0].numpy())
    table.add("pose enc+dec", "translation", mode, tr_j, tr_t[:, :, 0].numpy())
    if train:
      compare_running_stats(table, "pose encoder", pose_t, upd_p["batch_stats"])


def check_depth(table, nets, conv, x):
  with torch.no_grad():
    feats_t = nets["encoder"](nchw(x))
    disp_t = nets["depth"](feats_t)[("disp", 0)]
  feats_np = [nhwc(f) for f in feats_t]
  dec = jax.jit(DepthDecoder().apply)
  table.add("depth decoder", "disp (same features)", "-", dec(conv["depth"], feats_np),
            nhwc(disp_t))
  feats_j = jax.jit(lambda v, a: ResNetEncoder(18).apply(v, a, train=False))(conv["encoder"], x)
  table.add("encoder+depth", "disp (end to end)", "eval", dec(conv["depth"], feats_j), nhwc(disp_t))


def check_vfi(table, nets, conv, img0, img1):
  b = img0.shape[0]
  embt_np = np.full((b, 1, 1, 1), EMBT, np.float32)
  embt_t = torch.from_numpy(embt_np)
  flows = {}
  for size in ("large", "small"):
    name = f"IFRNet {size}"
    model = IFRNet(size)
    variables = conv[f"vfi_{size}"]
    with torch.no_grad():
      pred_t, f0_t, f1_t, m_t = nets[f"vfi_{size}"](nchw(img0), nchw(img1), embt_t)
      of0_t, of1_t, om_t = nets[f"vfi_{size}"](nchw(img0), nchw(img1), embt_t, onlyFlow=True)
    out = jax.jit(model.apply)(variables, img0, img1, embt_np)
    for key, ref in (("pred", pred_t), ("flow0", f0_t), ("flow1", f1_t), ("mask", m_t)):
      table.add(name, key, "-", out[key], nhwc(ref))
    of = jax.jit(lambda v, a, c, e: model.apply(v, a, c, e, method="flows"))(
        variables, img0, img1, embt_np)
    for key, got, ref in zip(("flow0", "flow1", "mask"), of, (of0_t, of1_t, om_t)):
      table.add(name, f"onlyFlow {key}", "-", got, nhwc(ref))
    flows[size] = tuple(nhwc(t) for t in (of0_t, of1_t, om_t))
  return flows


def check_fusion(table, nets, conv, frames, flows, rng):
  """Fusion (and depth_mf after it) on the same features, flows and mask for both sides."""
  with torch.no_grad():
    feats_t = [nets["encoder"](nchw(f)) for f in frames]  # prev, centre, next
  feats_np = [[nhwc(f) for f in fs] for fs in feats_t]
  b, h, w, _ = frames[0].shape
  cases = {"IFRNet-small flows": flows["small"],
           "random flows (σ=8 px)": (rng.normal(0, 8, (b, h, w, 2)).astype(np.float32),
                                     rng.normal(0, 8, (b, h, w, 2)).astype(np.float32),
                                     rng.random((b, h, w, 1), np.float32))}
  fuse = jax.jit(FusionModule().apply)
  dec = jax.jit(DepthDecoder().apply)
  for label, (flow_prev, flow_next, mask) in cases.items():
    with torch.no_grad():
      fused_t = nets["fusion_module"](feats_t, [nchw(flow_prev), nchw(flow_next)], nchw(mask))
      disp_t = nets["depth_mf"](fused_t)[("disp", 0)]
    fused_j = fuse(conv["fusion_module"], *feats_np, flow_prev, flow_next, mask)
    for i, (fj, ft) in enumerate(zip(fused_j, fused_t)):
      table.add("fusion module", f"level {i}, {label}", "-", fj, nhwc(ft))
    table.add("depth_mf decoder", f"disp, {label}", "-",
              dec(conv["depth_mf"], [nhwc(f) for f in fused_t]), nhwc(disp_t))


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("official_repo", None, "a checkout of LiuJF1226/Mono-ViFI", required=True,
                      flag_values=fv)
  flags.DEFINE_integer("height", 192, "input height", flag_values=fv)
  flags.DEFINE_integer("width", 640, "input width", flag_values=fv)
  flags.DEFINE_integer("batch", 2, "batch size", flag_values=fv)
  flags.DEFINE_integer("seed", 0, "seed of the weights and the inputs", flag_values=fv)
  flags.DEFINE_float("flow_gain", 20.0,
                     "scale of the random IFRNet flow outputs (default init gives < 1 px)",
                     flag_values=fv)
  flags.DEFINE_float("tol", 1e-4, "largest acceptable max rel error", flag_values=fv)
  flags.DEFINE_string("keep", None, "write the checkpoints and converted weights here instead of "
                      "a temporary folder", flag_values=fv)


def main(argv=None) -> int:
  args = cli.parse_flags(define_flags, argv, __doc__)
  jax.config.update("jax_default_matmul_precision", "highest")
  start = time.time()

  mods, shims = import_official(args.official_repo)
  try:
    commit = subprocess.run(["git", "-C", args.official_repo, "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True, check=False).stdout.strip()
  except OSError:  # no git
    commit = ""
  commit = commit or "unknown (not a git checkout)"
  print(f"official code: {os.path.abspath(args.official_repo)} (commit {commit})")
  for s in shims:
    print(f"shim: {s}")
  print(f"torch {torch.__version__}, jax {jax.__version__} on {jax.devices()[0].platform}; "
        f"input {args.batch}x{args.height}x{args.width}, seed {args.seed}")

  nets = build_official(mods, args.seed, args.flow_gain)
  with tempfile.TemporaryDirectory() as tmp:
    work = args.keep or tmp
    os.makedirs(work, exist_ok=True)
    paths = save_official(nets, work, args.height, args.width)
    conv = dict(run_converter([paths["depth"], "--kind", "depth", "--output",
                               os.path.join(work, "jax_depth")]))
    for size in ("large", "small"):
      out = os.path.join(work, f"jax_vfi_{size}")
      conv[f"vfi_{size}"] = run_converter([paths[size], "--kind", "vfi", "--vfi_size", size,
                                           "--output", out])["vfi"]

    rng = np.random.default_rng(args.seed)
    shape = (args.batch, args.height, args.width, 3)
    frames = [rng.random(shape, np.float32) for _ in range(3)]
    pair = np.concatenate(frames[:2], -1)
    table = Table(args.tol)
    check_encoders(table, nets, conv, frames[1], pair)
    check_depth(table, nets, conv, frames[1])
    flows = check_vfi(table, nets, conv, frames[0], frames[2])
    check_fusion(table, nets, conv, frames, flows, rng)
  print()
  print("max rel = max|jax − torch| / max|torch|; mode '-' = no BatchNorm (eval = train)")
  print(table.render())
  print(f"\nworst max rel {table.worst:.2e} (tolerance {args.tol:g}); {time.time() - start:.0f} s")
  return 0 if table.worst <= args.tol else 1


if __name__ == "__main__":
  cli.run(main)
