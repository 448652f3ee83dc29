"""TFDS builder for the synthetic driving world: generated locally, no download.

Each example is one frame of one sequence, rendered by
``mono_vifi_jax.data.synthetic``; triplets are formed later by index. The
splits hold whole sequences with disjoint seeds (train: ``seed_offset + i``,
test: ``TEST_SEED_OFFSET + seed_offset + i``), and shuffling is disabled so
the records of a split are ordered by (sequence, frame): record ``i`` and
``i + 1`` are consecutive frames unless ``frame_index`` wraps to 0.

Every record equals ``synthetic.render_frame(synthetic.make_scene(
sequence_id, synthetic.FAMILIES[family]), frame_index, height, width)``, where
``family`` is the builder config's (``"city"``, today's world, for the configs
``tiny``, ``small`` and ``kitti``; ``world_config(size, family)`` names the
others ``f"{size}_{family}"``, e.g. ``tiny_alley``, each its own store).

Works without TensorFlow: records are written as array_record (the builder's
default ``file_format``), images are PNG-encoded here with PIL (TFDS only needs
TF to encode NumPy images itself), and reading goes through
``tfds.data_source`` / ``as_data_source``, which decodes with NumPy and OpenCV.

Usage::

  builder = prepare(workdir, "tiny")          # writes <workdir>/tfds/...
  builder = prepare(workdir, "tiny", family="alley")  # .../mono_vifi_synthetic/tiny_alley/...
  ds = builder.as_data_source("train")        # random access, len(ds)
  ds = tfds.data_source("mono_vifi_synthetic/tiny", split="train",
                        data_dir=os.path.join(workdir, "tfds"))
  example = ds[0]  # {"image": uint8 [H, W, 3], "depth": float32 [H, W], ...}

Features of a record:
  image: uint8 [H, W, 3] RGB (stored as PNG).
  depth: float32 [H, W] z-depth in metres, in (0, synthetic.BACKDROP_DEPTH].
  K: float32 [3, 3] pixel intrinsics (fx = fy = focal_norm W, cx = W/2, cy = H/2;
    focal_norm = 0.58 but in the families with another field of view).
  K_norm: float32 [4, 4] KITTI-style normalised intrinsics.
  pose: float32 [4, 4] camera-to-world (x right, y down, z forward).
  dynamic: bool [H, W] pixels not fixed in the world (moving cars, backdrop).
  backdrop: bool [H, W] sky / far backdrop pixels.
  sequence_id: int64, the sequence's seed.
  frame_index: int32, frame number within the sequence (0-based).
  num_frames: int32, frames in the sequence.
"""

import dataclasses
import functools
import io
import os
from typing import Union

from etils import epath
import numpy as np
from PIL import Image
import tensorflow_datasets as tfds

from mono_vifi_jax.data import synthetic
from mono_vifi_jax.data.errors import DataError

# Test sequences use seeds from here on, disjoint from train seeds.
TEST_SEED_OFFSET = 1_000_000
# Subdirectory of the caller's workdir that holds TFDS data.
TFDS_SUBDIR = "tfds"


@dataclasses.dataclass(eq=False)
class SyntheticConfig(tfds.core.BuilderConfig):
  """Size of a generated dataset (images are ``height`` x ``width`` pixels) and
  its world (``family``, a ``synthetic.FAMILIES`` name)."""
  height: int = 192
  width: int = 640
  num_train_sequences: int = 40
  num_test_sequences: int = 8
  frames_per_sequence: int = 100
  seed_offset: int = 0
  family: str = "city"

  def seeds(self, split: str):
    base = self.seed_offset + (TEST_SEED_OFFSET if split == "test" else 0)
    count = self.num_test_sequences if split == "test" else self.num_train_sequences
    return [base + i for i in range(count)]


def _png(image: np.ndarray) -> bytes:
  buf = io.BytesIO()
  Image.fromarray(image).save(buf, format="png")
  return buf.getvalue()


# The sizes: the builder configs of the "city" world keep these names.
SIZES = {
    "tiny": SyntheticConfig(name="tiny", description="48x160, 2+1 sequences of 4 frames (tests).",
                            height=48, width=160, num_train_sequences=2, num_test_sequences=1,
                            frames_per_sequence=4),
    "small": SyntheticConfig(name="small", description="96x320, 20+4 sequences of 50 frames.",
                             height=96, width=320, num_train_sequences=20, num_test_sequences=4,
                             frames_per_sequence=50),
    "kitti": SyntheticConfig(name="kitti", description="192x640, 40+8 sequences of 100 frames.",
                             height=192, width=640, num_train_sequences=40, num_test_sequences=8,
                             frames_per_sequence=100),
}


@functools.lru_cache(maxsize=None)  # One object per config: TFDS checks identity.
def world_config(size: str, family: str = "city") -> SyntheticConfig:
  """The builder config of size ``size`` (a ``SIZES`` name) in world ``family``.

  ``"city"`` gives the size's own config (name ``size``, so that stores built
  before families existed stay valid); another family gives ``f"{size}_{family}"``.

  Raises:
    ValueError: an unknown size or family, naming the known ones.
  """
  if size not in SIZES:
    raise ValueError(f"unknown synthetic size {size!r}; the sizes are {', '.join(SIZES)}")
  synthetic.family(family)  # Raises for an unknown family.
  base = SIZES[size]
  if family == "city":
    return base
  return dataclasses.replace(base, name=f"{size}_{family}", family=family,
                             description=f"{base.description[:-1]}, world family {family!r}.")


class MonoVifiSynthetic(tfds.core.GeneratorBasedBuilder):
  """Procedural KITTI-like driving sequences; one record per frame."""

  VERSION = tfds.core.Version("1.0.0")
  RELEASE_NOTES = {"1.0.0": "First version."}
  BUILDER_CONFIGS = [world_config(size, family) for family in synthetic.FAMILIES
                     for size in SIZES]
  DEFAULT_CONFIG_NAME = "tiny"
  # TFDS 4.9.10 derives this through `importlib_resources`, a backport it only
  # installs on Python < 3.9; naming the file directly avoids that import.
  code_path = epath.Path(__file__)

  def __init__(self, *, data_dir, file_format="array_record", **kwargs):
    # Never fall back to ~/tensorflow_datasets behind the caller's back.
    if data_dir is None:
      raise ValueError("MonoVifiSynthetic needs an explicit data_dir")
    super().__init__(data_dir=data_dir, file_format=file_format, **kwargs)

  def _info(self) -> tfds.core.DatasetInfo:
    cfg = self.builder_config
    hw = (cfg.height, cfg.width)
    mask = lambda: tfds.features.Tensor(shape=hw, dtype=np.bool_, encoding="zlib")
    return tfds.core.DatasetInfo(
        builder=self,
        description=__doc__,
        features=tfds.features.FeaturesDict({
            "image": tfds.features.Image(shape=hw + (3,), encoding_format="png"),
            "depth": tfds.features.Tensor(shape=hw, dtype=np.float32, encoding="zlib"),
            "K": tfds.features.Tensor(shape=(3, 3), dtype=np.float32),
            "K_norm": tfds.features.Tensor(shape=(4, 4), dtype=np.float32),
            "pose": tfds.features.Tensor(shape=(4, 4), dtype=np.float32),
            "dynamic": mask(),
            "backdrop": mask(),
            "sequence_id": np.int64,
            "frame_index": np.int32,
            "num_frames": np.int32,
        }),
        # Keep (sequence, frame) order so that triplets can be formed by index.
        disable_shuffling=True,
    )

  def _split_generators(self, dl_manager):
    del dl_manager  # Nothing to download.
    return {split: self._generate_examples(self.builder_config.seeds(split))
            for split in ("train", "test")}

  def _generate_examples(self, seeds):
    cfg = self.builder_config
    sequences = synthetic.render_sequences(seeds, cfg.frames_per_sequence, cfg.height, cfg.width,
                                 synthetic.family(cfg.family))
    for seed, seq in zip(seeds, sequences):
      for t in range(cfg.frames_per_sequence):
        yield f"{seed:08d}_{t:06d}", {
            "image": _png(seq["image"][t]),
            "depth": seq["depth"][t],
            "K": seq["K"][t],
            "K_norm": seq["K_norm"][t],
            "pose": seq["pose"][t],
            "dynamic": seq["dynamic"][t],
            "backdrop": seq["backdrop"][t],
            "sequence_id": seed,
            "frame_index": t,
            "num_frames": cfg.frames_per_sequence,
        }


def prepare(workdir: str, config: Union[str, SyntheticConfig] = "tiny",
            family: str = "city") -> MonoVifiSynthetic:
  """Generates (once) the dataset under ``<workdir>/tfds`` and returns its builder.

  Args:
    workdir: the caller's working directory; nothing is written elsewhere.
    config: a size (``"tiny"``, ``"small"``, ``"kitti"``; see ``SIZES``), any
      BUILDER_CONFIGS name (e.g. ``"tiny_alley"``), or a custom
      ``SyntheticConfig`` (give it a unique ``name``; ``family`` is then its own).
    family: the world (a ``synthetic.FAMILIES`` name) when ``config`` is a size.

  Raises:
    ValueError: an unknown size, config name or family (naming the known ones).
  """
  if isinstance(config, str):
    named = {c.name: c for c in MonoVifiSynthetic.BUILDER_CONFIGS}
    if config in SIZES:
      config = world_config(config, family)
    elif config not in named:
      raise ValueError(f"unknown synthetic config {config!r}; the sizes are "
                       f"{', '.join(SIZES)} (and the families {', '.join(synthetic.FAMILIES)})")
    elif family != "city":
      raise ValueError(f"synthetic config {config!r} already names its world; pass a size "
                       f"({', '.join(SIZES)}) with family={family!r}")
    else:
      config = named[config]
  elif family != "city" and family != config.family:
    raise ValueError(f"family={family!r} contradicts the custom config's family "
                     f"{config.family!r}")
  synthetic.family(config.family)  # Raises for an unknown family.
  data_dir = os.path.join(workdir, TFDS_SUBDIR)
  builder = MonoVifiSynthetic(data_dir=data_dir, config=config)
  from mono_vifi_jax.data import frame_store  # pylint: disable=import-outside-toplevel
  frame_store.prepare_locally(builder, download_dir=os.path.join(data_dir, "downloads"),
                              # No network: never look for a prepared copy on GCS.
                              download_config=tfds.download.DownloadConfig(try_download_gcs=False))
  return builder


class VirtualFrames:
  """The exact frames between a triplet's frames, for the records of a store built here.

  A record is ``synthetic.render_frame(make_scene(sequence_id, family), frame_index,
  h, w)``; the frames at ``(prev + centre) / 2`` and ``(centre + next) / 2`` are
  rendered the same way. They are what the teacher's virtual frames n_t and p_t
  stand for (t ∓ ½ at stride 1, t ∓ s/2 at stride s). A ``samples.VirtualFrameSource``
  (``loss.virtual_frames="exact"``; not official, as a video holds no such frames).

  Args:
    family: the store's world (a ``synthetic.FAMILIES`` name).
    cache: keep every frame rendered (~92 kB at 96×320); dict reads and writes are
      atomic, so the pipeline's worker threads may share it.
  """

  def __init__(self, family: str = "city", cache: bool = True):
    self.config = synthetic.family(family)
    self.family = family
    self._scenes = {}
    self._frames = {} if cache else None

  def _scene(self, seed: int):
    if seed not in self._scenes:
      self._scenes[seed] = synthetic.make_scene(seed, self.config)
    return self._scenes[seed]

  def frame(self, seed: int, time: float, height: int, width: int) -> np.ndarray:
    """uint8 ``[height, width, 3]``: world ``seed`` at frame time ``time``."""
    key = (int(seed), float(time), int(height), int(width))
    if self._frames is not None and key in self._frames:
      return self._frames[key]
    img = synthetic.render_frame(self._scene(int(seed)), float(time), height, width)["image"]
    if self._frames is not None:
      img.setflags(write=False)
      self._frames[key] = img
    return img

  def __call__(self, records):
    """The two native frames between ``records`` (prev, centre, next), uint8 ``[h, w, 3]``.

    Raises:
      DataError: a record without ``sequence_id`` / ``frame_index``, or records of
        different sequences.
    """
    if any("sequence_id" not in r or "frame_index" not in r for r in records):
      raise DataError("the triplet's records", "no sequence_id / frame_index, so no frame "
                      "between them can be rendered", "Train on a store of the built-in "
                      "synthetic world (data.name=synthetic)")
    seeds = {int(r["sequence_id"]) for r in records}
    if len(seeds) != 1:
      raise DataError(f"sequences {sorted(seeds)}", "one triplet spans several sequences",
                      "Rebuild the store")
    seed = seeds.pop()
    h, w = np.asarray(records[1]["image"]).shape[:2]
    idx = [float(r["frame_index"]) for r in records]
    return [self.frame(seed, (idx[0] + idx[1]) / 2, h, w),
            self.frame(seed, (idx[1] + idx[2]) / 2, h, w)]

  def check(self, record) -> None:
    """Raises a ``DataError`` unless ``record``'s image is this world's frame at its index."""
    img = np.asarray(record["image"])
    again = synthetic.render_frame(self._scene(int(record["sequence_id"])),
                                   float(record["frame_index"]), *img.shape[:2])["image"]
    if not np.array_equal(img, again):
      raise DataError(f"sequence {int(record['sequence_id'])} frame {int(record['frame_index'])}",
                      f"the stored image is not the {self.family!r} world's frame, so the "
                      "frames between records would not be exact", "Set data.synthetic_family "
                      "to the store's world, or rebuild the store")
