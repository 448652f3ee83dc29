"""The one exception the data readers and the input pipeline raise for bad input.

Every reader checks its input (split files, images, intrinsics, sequence
lengths, requested sizes) before it writes or yields anything, and reports the
first problem as a ``DataError`` whose message names the offending file or value
and says what to do about it. ``DataError`` subclasses ``ValueError`` so callers
that already catch ``ValueError`` keep working.
"""

import os
from typing import Union

PathLike = Union[str, os.PathLike]


class DataError(ValueError):
  """Bad dataset input: ``"<what>: <problem>. <fix>"``.

  Attributes:
    what: the file, split line or option at fault (a string).
    problem: what is wrong with it.
    fix: what the user should do.
  """

  def __init__(self, what: Union[PathLike, str], problem: str, fix: str):
    self.what = os.fspath(what) if isinstance(what, os.PathLike) else str(what)
    self.problem = problem
    self.fix = fix
    super().__init__(f"{self.what}: {problem}. {fix}")

  def __reduce__(self):
    # The default reduce would call DataError(message) and fail; keep the parts.
    return (type(self), (self.what, self.problem, self.fix))
