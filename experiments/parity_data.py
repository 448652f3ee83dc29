"""Parity of our training samples with the official data loaders, key by key.

  python experiments/parity_data.py --official_repo /path/to/Mono-ViFI
  python experiments/parity_data.py --official_repo /path/to/Mono-ViFI --dataset kitti --samples 16

``parity_step.py`` checks that the same batch gives the same loss; this checks
that the same raw frames and the same random draws give the same batch. The
official ``KITTIRAWDataset`` and ``CityscapesDataset`` are imported from a
checkout (nothing of them is copied here) and given small folders in their own
layouts, written from the built-in synthetic world:

* KITTI: ``<raw>/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/*.png`` at
  KITTI's 1242×375, and a split file of ``folder frame l`` lines. Our store is
  built from the same folder with ``data.kitti.build_kitti``.
* Cityscapes: a raw ``leftImg8bit_sequence/train`` and ``camera/train`` tree at
  2048×1024 (one ``camera.json`` per sequence, as the archive has). The
  official ``prepare_cityscapes.py`` turns it into its stacked-triplet
  training images and ``_cam.txt`` files, which the official loader reads; our
  store is built from the raw tree with ``data.cityscapes.build_cityscapes``,
  whose preprocessing (LANCZOS to 1024×512, top 75 %, intrinsics) is ours.

The official loader then produces each sample with its own random draws,
which are recorded rather than replaced: its module-level ``random`` becomes a
recorder over a seeded ``random.Random`` (the colour and flip coins, the
affine ratio, crop and angle), and each ``ColorJitter`` call records the
image it was given and the order and factors it drew. Our
``samples.sample_from_draws`` makes the sample from those draws. Each
ColorJitter draw is matched to the image it augmented by that image's pixels.

The table lists, per key, the largest difference: in grey levels (1/255) for
images, exactly for the geometry (K, K⁻¹, Rc, ratio, angle, box) and the
validity masks. Goal: geometry and masks equal, images within 1 grey level.
Exits with status 1 when a key misses it.

Runtime shims, reported when used: PIL's ``Image.ANTIALIAS`` (removed in
Pillow 10) is set to ``Image.LANCZOS``, which it was an alias of;
``skimage`` (only the loaders' depth code uses it) and ``joblib`` (only
``prepare_cityscapes.py``'s parallel loop; a sequential one is given) are
stubbed when not installed; ``datasets/__init__.py`` is bypassed.
"""

import contextlib
import importlib
import json
import os
import random
import subprocess
import sys
import tempfile
import types
from typing import Dict, List, Sequence, Tuple

from absl import flags
import numpy as np
from PIL import Image

from mono_vifi_jax import cli
from mono_vifi_jax.data import augment, cityscapes, frame_store, kitti, samples, synthetic

KITTI_DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"
KITTI_NATIVE = (375, 1242)           # (h, w) of KITTI's raw frames
CITYSCAPES_NATIVE = (1024, 2048)     # (h, w) of Cityscapes' raw frames
CITY, CITY_SEQ = "synthcity", "000000"
# Keys compared exactly (geometry and masks) and in grey levels (images).
EXACT = ("K", "inv_K", "Rc", "ratio", "angle", "box", "valid_mask_rec", "valid_mask_cons")
IMAGES = ("frames", "frames_aug", "frames_affine", "frame_affine_aug")


# --------------------------------------------------------------------------- the official side

def import_official_datasets(repo: str, shims: List[str]) -> types.ModuleType:
  """The official ``datasets`` package (its ``__init__`` bypassed), with the loaders' modules."""
  repo = os.path.abspath(repo)
  if not os.path.isfile(os.path.join(repo, "datasets", "mono_dataset.py")):
    raise SystemExit(f"error: {repo} does not look like a Mono-ViFI checkout "
                     "(no datasets/mono_dataset.py)")
  if not hasattr(Image, "ANTIALIAS"):
    Image.ANTIALIAS = Image.LANCZOS
    shims.append("PIL.Image.ANTIALIAS: set to Image.LANCZOS (its old alias; removed in Pillow 10)")
  try:
    importlib.import_module("skimage.transform")
  except ImportError:
    sk = types.ModuleType("skimage")
    sk.transform = types.ModuleType("skimage.transform")
    sys.modules.update({"skimage": sk, "skimage.transform": sk.transform})
    shims.append("skimage: stubbed (not installed; only the loaders' depth code uses it)")
  pkg = types.ModuleType("datasets")
  pkg.__path__ = [os.path.join(repo, "datasets")]
  sys.modules["datasets"] = pkg
  shims.append("datasets/__init__.py: bypassed (it imports every loader); mono_dataset, "
               "kitti_dataset and cityscapes_dataset are imported directly")
  if repo not in sys.path:
    sys.path.insert(0, repo)  # kitti_dataset imports kitti_utils from the checkout's root
  for name in ("mono_dataset", "kitti_dataset", "cityscapes_dataset"):
    setattr(pkg, name, importlib.import_module(f"datasets.{name}"))
  return pkg


class RecordingRandom:
  """Stands in for the ``random`` module in the official loader; records every U[0, 1) draw."""

  def __init__(self, seed: int):
    self._rng = random.Random(seed)
    self.uniforms: List[float] = []

  def random(self) -> float:
    u = self._rng.random()
    self.uniforms.append(u)
    return u

  def uniform(self, a, b) -> float:
    return a + (b - a) * self.random()  # CPython's random.uniform


@contextlib.contextmanager
def recording(mono_dataset, seed: int):
  """Records the loader's ``random`` draws and every ColorJitter call while active.

  Yields ``(RecordingRandom, calls)``, ``calls`` a list of ``(input uint8 array,
  output uint8 array, augment.ColorJitterParams)`` in call order.
  """
  from torchvision import transforms  # pylint: disable=import-outside-toplevel
  jitter_cls = transforms.ColorJitter
  forward, get_params = jitter_cls.forward, jitter_cls.get_params
  calls: List[Tuple[np.ndarray, np.ndarray, augment.ColorJitterParams]] = []
  rec = RecordingRandom(seed)

  def recorded_forward(self, img):
    drawn = []

    def recorded_get_params(*args):
      out = get_params(*args)
      drawn.append(out)
      return out

    jitter_cls.get_params = staticmethod(recorded_get_params)
    try:
      result = forward(self, img)
    finally:
      jitter_cls.get_params = get_params
    order, b, c, s, h = drawn[0]
    calls.append((np.asarray(img).copy(), np.asarray(result).copy(), augment.ColorJitterParams(
        tuple(int(i) for i in order), float(b), float(c), float(s), float(h))))
    return result

  saved = mono_dataset.random
  mono_dataset.random = rec
  jitter_cls.forward = recorded_forward
  try:
    yield rec, calls
  finally:
    mono_dataset.random = saved
    jitter_cls.forward = forward
    jitter_cls.get_params = get_params


def as_uint8(t) -> np.ndarray:
  """A ``ToTensor`` image ``[3, h, w]`` in [0, 1] back to uint8 ``[h, w, 3]`` (exact)."""
  return np.rint(np.asarray(t, np.float64).transpose(1, 2, 0) * 255.0).astype(np.uint8)


def draws_from_record(rec: RecordingRandom, calls, item, use_affine: bool) -> samples.SampleDraws:
  """The official sample's draws as ``SampleDraws``.

  The ColorJitter draw of each augmented image is the call that was given that
  image and returned that image's augmented copy (by their pixels: frames that
  are copies of the centre frame are told apart by their outputs).
  """
  u = rec.uniforms
  n = 2 + 4 * int(use_affine)
  if len(u) != n:
    raise AssertionError(f"the loader drew {len(u)} uniforms, expected {n}")
  color, flip = u[0] > 0.5, u[1] > 0.5
  jitters = []
  if color:
    wanted = [("color", k) for k in (-1, 0, 1)] + [("color_affine", 0)] * int(use_affine)
    for name, k in wanted:
      img, aug = as_uint8(item[(name, k, 0)]), as_uint8(item[(f"{name}_aug", k, 0)])
      hits = [p for arr, out, p in calls
              if arr.shape == img.shape and np.array_equal(arr, img) and np.array_equal(out, aug)]
      if len(set(hits)) != 1:
        raise AssertionError(f"{len(set(hits))} distinct ColorJitter calls made {name}_aug {k}")
      jitters.append(hits[0])
  elif calls:
    raise AssertionError("ColorJitter ran although the colour coin said no")
  return samples.SampleDraws(bool(color), bool(flip),
                             np.asarray(u[2:6], np.float64) if use_affine else None,
                             tuple(jitters))


def official_as_ours(item, use_affine: bool) -> Dict[str, np.ndarray]:
  """The official sample dict in our keys and layouts (NHWC, K 3×3, ...)."""
  nhwc = lambda t: np.asarray(t, np.float32).transpose(1, 2, 0)
  out = {
      "frames": np.stack([nhwc(item[("color", k, 0)]) for k in (-1, 0, 1)]),
      "frames_aug": np.stack([nhwc(item[("color_aug", k, 0)]) for k in (-1, 0, 1)]),
      "K": np.asarray(item[("K", 0)], np.float32)[:3, :3],
      "inv_K": np.asarray(item[("inv_K", 0)], np.float32),
  }
  if use_affine:
    out.update({
        "frames_affine": np.stack([nhwc(item[("color_affine", k, 0)]) for k in (-1, 0, 1)]),
        "frame_affine_aug": nhwc(item[("color_affine_aug", 0, 0)]),
        "Rc": np.asarray(item["Rc"], np.float32),
        "ratio": np.asarray(item["ratio_local"], np.float32)[0],
        "angle": np.asarray(item["angle"], np.float32)[0],
        "box": np.asarray(item["box"], np.int64),
        "valid_mask_rec": nhwc(item["valid_mask_rec"]),
        "valid_mask_cons": nhwc(item["valid_mask_cons"]),
    })
  return out


# --------------------------------------------------------------------------- the raw folders

def write_kitti(root: str, frames: int, seed: int) -> Tuple[str, List[str]]:
  """KITTI raw layout of one synthetic drive; returns (raw root, a split line per frame).

  The first and last lines lack a neighbour: both loaders then use copies of
  the centre frame for both neighbours.
  """
  seq = synthetic.render_sequence(seed, frames, *KITTI_NATIVE)
  out = os.path.join(root, KITTI_DRIVE, "image_02", "data")
  os.makedirs(out)
  for i, img in enumerate(seq["image"]):
    Image.fromarray(img).save(os.path.join(out, f"{i:010d}.png"))
  return root, [f"{KITTI_DRIVE} {i} l" for i in range(frames)]


def _city_name(frame: int) -> str:
  return f"{CITY}_{CITY_SEQ}_{frame:06d}"


def write_cityscapes(root: str, frames: int, seed: int) -> Tuple[str, List[str]]:
  """Raw Cityscapes layout of one synthetic sequence; returns (root, split lines)."""
  h, w = CITYSCAPES_NATIVE
  seq = synthetic.render_sequence(seed, frames, h, w)
  img_dir = os.path.join(root, "leftImg8bit_sequence", "train", CITY)
  cam_dir = os.path.join(root, "camera", "train", CITY)
  os.makedirs(img_dir)
  os.makedirs(cam_dir)
  for i, img in enumerate(seq["image"]):
    Image.fromarray(img).save(os.path.join(img_dir, f"{_city_name(i)}_leftImg8bit.png"))
  k = seq["K"][0]
  camera = {"intrinsic": {"fx": float(k[0, 0]), "fy": float(k[1, 1]), "u0": float(k[0, 2]),
                          "v0": float(k[1, 2])}}
  with open(os.path.join(cam_dir, f"{_city_name(frames // 2)}_camera.json"), "w") as f:
    json.dump(camera, f)
  gap = cityscapes.FRAME_GAP
  return root, [f"{CITY} {_city_name(i)}" for i in range(gap, frames - gap)]


def run_prepare_cityscapes(repo: str, raw: str, dump: str, shims: List[str]) -> None:
  """The official ``prepare_cityscapes.py`` (1024×512, triplets) in a subprocess."""
  env = dict(os.environ)
  try:
    importlib.import_module("joblib")
  except ImportError:
    stub_dir = os.path.join(dump + "_shims")
    os.makedirs(stub_dir, exist_ok=True)
    with open(os.path.join(stub_dir, "joblib.py"), "w") as f:
      f.write("def delayed(fn):\n  return lambda *a, **k: (fn, a, k)\n\n"
              "class Parallel:\n  def __init__(self, **kwargs):\n    pass\n\n"
              "  def __call__(self, jobs):\n    return [fn(*a, **k) for fn, a, k in jobs]\n")
    env["PYTHONPATH"] = os.pathsep.join([stub_dir, env.get("PYTHONPATH", "")])
    shims.append("joblib: a sequential stand-in (not installed; prepare_cityscapes.py's loop)")
  w, h = cityscapes.TRAIN_SIZE
  subprocess.run([sys.executable, os.path.join(repo, "prepare_cityscapes.py"), "--dataset_dir",
                  raw, "--dump_root", dump, "--seq_length", "3", "--img_width", str(w),
                  "--img_height", str(h), "--num_threads", "1"], check=True, env=env,
                 stdout=subprocess.DEVNULL)


# --------------------------------------------------------------------------- comparison

class Table:
  """Per (dataset, key): the largest difference over the samples, and whether it is within goal."""

  def __init__(self):
    self.worst: Dict[Tuple[str, str], float] = {}

  def add(self, dataset: str, key: str, ours, official) -> None:
    ours, official = np.asarray(ours, np.float64), np.asarray(official, np.float64)
    if ours.shape != official.shape:
      raise AssertionError(f"{dataset}/{key}: shape {ours.shape} vs official {official.shape}")
    err = float(np.max(np.abs(ours - official))) if ours.size else 0.0
    if key in IMAGES:
      err *= 255.0
    self.worst[(dataset, key)] = max(err, self.worst.get((dataset, key), 0.0))

  @staticmethod
  def within(key: str, err: float) -> bool:
    return err == 0.0 if key in EXACT else err <= 1.0 + 1e-6

  def render(self) -> str:
    lines = ["| dataset | key | largest difference | goal | |", "|---|---|---|---|---|"]
    for (dataset, key), err in self.worst.items():
      unit, goal = ("grey levels", "≤ 1") if key in IMAGES else ("", "= 0")
      lines.append(f"| {dataset} | {key} | {err:.3g} {unit} | {goal} | "
                   f"{'ok' if self.within(key, err) else 'FAIL'} |")
    return "\n".join(lines)

  @property
  def ok(self) -> bool:
    return all(self.within(key, err) for (_, key), err in self.worst.items())


def compare_samples(table: Table, dataset: str, official_ds, mono_dataset, split, n: int,
                    seed: int, use_affine: bool, height: int, width: int) -> Dict[str, int]:
  """Runs ``n`` official samples and ours from their draws; returns counts of the coins."""
  counts = {"color_aug": 0, "flip": 0}
  for i in range(n):
    with recording(mono_dataset, seed * 100003 + i) as (rec, calls):
      item = official_ds[i]
    draws = draws_from_record(rec, calls, item, use_affine)
    counts["color_aug"] += int(draws.color_aug)
    counts["flip"] += int(draws.flip)
    ours = samples.sample_from_draws(split, i, draws, height=height, width=width)
    for key, want in official_as_ours(item, use_affine).items():
      table.add(dataset, key, ours[key], want)
  return counts


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("official_repo", None, "a checkout of LiuJF1226/Mono-ViFI", required=True,
                      flag_values=fv)
  flags.DEFINE_enum("dataset", "both", ("kitti", "cityscapes", "both"), "the loaders to compare",
                    flag_values=fv)
  flags.DEFINE_integer("height", 192, "network input height", flag_values=fv)
  flags.DEFINE_integer("width", 640, "network input width", flag_values=fv)
  flags.DEFINE_integer("samples", 8, "training samples per dataset", flag_values=fv)
  flags.DEFINE_integer("seed", 0, "world and draws", flag_values=fv)
  flags.DEFINE_boolean("no_affine", False, "the loaders without the affine view", flag_values=fv)


def main(argv: Sequence[str] = None) -> int:
  args = cli.parse_flags(define_flags, argv, __doc__)
  samples.check_size(args.height, args.width)
  repo = os.path.abspath(args.official_repo)
  shims: List[str] = []
  ds = import_official_datasets(repo, shims)
  use_affine = not args.no_affine
  table, counts = Table(), {}
  with tempfile.TemporaryDirectory() as tmp:
    if args.dataset in ("kitti", "both"):
      raw, lines = write_kitti(os.path.join(tmp, "kitti_raw"), args.samples, args.seed)
      split_file = os.path.join(tmp, "kitti_train.txt")
      with open(split_file, "w") as f:
        f.write("\n".join(lines) + "\n")
      store = kitti.build_kitti(raw, os.path.join(tmp, "kitti_store"), {"train": split_file},
                                build_workers=1)
      official = ds.kitti_dataset.KITTIRAWDataset(
          raw, lines, args.height, args.width, [0, -1, 1], 1, use_affine, is_train=True,
          img_ext=".png")
      counts["kitti"] = compare_samples(table, "kitti", official, ds.mono_dataset,
                                        frame_store.open_split(store, "train"), len(lines),
                                        args.seed, use_affine, args.height, args.width)
    if args.dataset in ("cityscapes", "both"):
      gap = cityscapes.FRAME_GAP
      raw, lines = write_cityscapes(os.path.join(tmp, "cs_raw"), args.samples + 2 * gap,
                                    args.seed + 1)
      dump = os.path.join(tmp, "cs_preprocessed")
      run_prepare_cityscapes(repo, raw, dump, shims)
      split_file = os.path.join(tmp, "cs_train.txt")
      with open(split_file, "w") as f:
        f.write("\n".join(lines) + "\n")
      store = cityscapes.build_cityscapes(raw, os.path.join(tmp, "cs_store"),
                                          train_files=split_file, build_workers=1)
      official = ds.cityscapes_dataset.CityscapesDataset(
          dump, lines, args.height, args.width, [0, -1, 1], 1, use_affine, is_train=True,
          img_ext=".png")
      counts["cityscapes"] = compare_samples(
          table, "cityscapes", official, ds.mono_dataset, frame_store.open_split(store, "train"),
          len(lines), args.seed + 1, use_affine, args.height, args.width)
  for s in shims:
    print(f"shim: {s}")
  for name, c in counts.items():
    print(f"{name}: {args.samples} samples at {args.width}x{args.height}, colour-augmented "
          f"{c['color_aug']}, flipped {c['flip']}, affine {'on' if use_affine else 'off'}")
  print(table.render())
  print("data parity: " + ("ok" if table.ok else "FAILED"))
  return 0 if table.ok else 1


if __name__ == "__main__":
  cli.run(main)
