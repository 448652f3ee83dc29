"""Depth of a video frame by frame, each frame's encoder features computed once.

``Predictor.predict`` scores a triplet (−1, 0, +1) as a unit, so over a video
every frame goes through the encoder three times: as the next, the centre and
the previous frame of three samples. ``StreamingPredictor`` takes frames one at
a time, encodes each once when it arrives and keeps the features of the last
two frames; the depth of frame k is produced when frame k + 1 arrives (one
frame of latency), from

* the cached features of frames k − 1, k and k + 1 (the fusion's three inputs,
  and frame k's for the single-frame decoder);
* IFRNet's flows and mask of the pair (k − 1, k + 1). Each pair is used by one
  frame only, and IFRNet normalises its two inputs by the pair's mean, so there
  is nothing to reuse inside it.

The ends follow ``experiments/predict.py`` and the official ``test_video.py``:
the first and the last frame (and a lone frame) use the frame itself as both
neighbours. Results equal ``Predictor.predict`` on the same triplets up to
float32 rounding: batch-1 convolutions replace the batch-3 encoder call (the
trained demo's networks at 64×192 gave identical disparities; programs compiled
without XLA's optimisations differ by up to 3e-5 relative).

Two jitted programs, each compiled once per network size: ``encode`` (one frame,
with its mirror image when post-processing) and ``decode`` (interpolator flows,
fusion and decoders of one centre frame).
"""

import collections
from typing import Any, Dict, Iterable, Iterator, List, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import xla_options
from mono_vifi_jax.evaluation import protocols
from mono_vifi_jax.evaluation import predictor as predictor_lib
from mono_vifi_jax.evaluation.predictor import Predictor
from mono_vifi_jax.mono_vifi import Networks


class Frame(NamedTuple):
  """One frame as the stream keeps it: its network input and encoder features."""
  index: int
  image: jax.Array                  # [n, h, w, 3], n = 2 with the mirrored copy
  feats: Dict[str, Any]             # encoder name -> its feature list


class Output(NamedTuple):
  """The depth of one frame: ``disp``/``disp_mf`` ``[h, w]`` sigmoid disparities."""
  index: int
  disps: Dict[str, np.ndarray]
  is_end: bool                      # first or last frame: its own neighbours


@xla_options.jit(static_argnames=("nets", "name"))
def encode(variables: Mapping[str, Any], image: jax.Array, *, nets: Networks, name: str):
  """Encoder features of ``image`` ``[n, h, w, 3]`` (eval-mode BatchNorm)."""
  return nets.encoder.apply(variables[name], image, train=False)


@xla_options.jit(static_argnames=("nets", "single", "multi", "post_process"))
def decode(variables: Mapping[str, Any], prev: jax.Array, nxt: jax.Array, f_prev, f_centre,
           f_next, f_single, *, nets: Networks, single: bool, multi: bool,
           post_process: bool) -> Dict[str, jax.Array]:
  """The disparities of one centre frame from its cached features.

  Args:
    variables: ``{network: variables}``.
    prev, nxt: ``[n, h, w, 3]`` neighbour images (the interpolator's pair).
    f_prev, f_centre, f_next: the multi-frame encoder's features of the three frames.
    f_single: the single-frame encoder's features of the centre frame.
    nets, single, multi: the modules and which outputs to compute (static).
    post_process: entry 1 of each batch is the mirrored frame; blend it in.

  Returns:
    ``{"disp": [h, w]}`` and/or ``{"disp_mf": [h, w]}``.
  """
  out = {}
  if multi:
    out["disp_mf"] = predictor_lib.multi_frame_disparity(variables, prev, nxt, f_prev, f_centre,
                                                         f_next, nets=nets)
  if single:
    out["disp"] = nets.depth.apply(variables["depth"], f_single)[..., 0]
  if post_process:
    return {k: protocols.post_process_disparity(v[:1], v[1:, :, ::-1])[0] for k, v in out.items()}
  return {k: v[0] for k, v in out.items()}


class StreamingPredictor:
  """Frame-at-a-time depth with one frame of latency, on a ``Predictor``'s networks.

  Usage::

    stream = StreamingPredictor(Predictor(weights, model="both"))
    for out in stream.run(frames):          # frames: any iterable of RGB images
      out.index, out.disps["disp_mf"]       # [h, w] at the network size

  or ``push(frame)`` (returns the outputs that became ready: none for the first
  frame, then the previous frame's) and ``finish()`` (the last frame's).
  """

  def __init__(self, predictor: Predictor):
    self.predictor = predictor
    self.model = predictor.model
    self.single = self.model in ("single", "both")
    self.multi = self.model in ("multi", "both")
    variables = predictor.variables
    self._mf_encoder = "encoder_mf" if "encoder_mf" in variables else "encoder"
    self._encoders = tuple(dict.fromkeys(
        ([self._mf_encoder] if self.multi else []) + (["encoder"] if self.single else [])))
    self._window: collections.deque = collections.deque(maxlen=3)
    self._count = 0

  def _frame(self, image: np.ndarray) -> Frame:
    x = jnp.asarray(self.predictor.prepare(image))[None]
    if self.predictor.post_process:
      x = jnp.concatenate([x, x[:, :, ::-1]], axis=0)
    feats = {name: encode(self.predictor.variables, x, nets=self.predictor.nets, name=name)
             for name in self._encoders}
    return Frame(self._count, x, feats)

  def _output(self, prev: Frame, centre: Frame, nxt: Frame, is_end: bool) -> Output:
    mf = self._mf_encoder
    none = centre.feats[self._encoders[0]]  # a placeholder the program does not read
    disps = decode(self.predictor.variables, prev.image, nxt.image,
                   prev.feats[mf] if self.multi else none, centre.feats[mf] if self.multi else none,
                   nxt.feats[mf] if self.multi else none,
                   centre.feats["encoder"] if self.single else none, nets=self.predictor.nets,
                   single=self.single, multi=self.multi, post_process=self.predictor.post_process)
    return Output(centre.index, {k: np.asarray(v) for k, v in disps.items()}, is_end)

  def push(self, image: np.ndarray) -> List[Output]:
    """Adds the next frame (RGB, any size); returns the outputs it completes (0 or 1)."""
    self._window.append(self._frame(image))
    self._count += 1
    w = self._window
    if len(w) == 2:  # the first frame, now known not to be the last
      return [self._output(w[0], w[0], w[0], True)]
    if len(w) == 3:
      return [self._output(w[0], w[1], w[2], False)]
    return []

  def finish(self) -> List[Output]:
    """Ends the stream: the last frame's output (its own neighbours). Resets the stream."""
    out = []
    if self._window:
      last = self._window[-1]
      out = [self._output(last, last, last, True)]
    self._window.clear()
    self._count = 0
    return out

  def run(self, images: Iterable[np.ndarray]) -> Iterator[Output]:
    """Outputs of a whole sequence, in frame order, one frame behind the input."""
    for image in images:
      yield from self.push(image)
    yield from self.finish()


def stream_disparities(predictor: Predictor, images: Iterable[np.ndarray]) -> Dict[str, np.ndarray]:
  """Every frame's disparities ``{key: [N, h, w]}`` of a sequence, streamed."""
  outs = collections.defaultdict(list)
  for out in StreamingPredictor(predictor).run(images):
    for k, v in out.disps.items():
      outs[k].append(v)
  return {k: np.stack(v) for k, v in outs.items()}
