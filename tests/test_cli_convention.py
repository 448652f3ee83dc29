"""Every script in ``experiments/`` has one command line: absl flags defined on a fresh
``FlagValues`` and parsed by ``cli.parse_flags``, ``cli.run`` as its ``__main__`` entry, and a
``--help`` that lists each of its flags and exits 0."""

import ast
import concurrent.futures
import os
import pathlib
import re
import subprocess
import sys

from absl import flags
import pytest

import experiment_scripts
from mono_vifi_jax import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.name for p in (ROOT / "experiments").glob("*.py"))
PENDING = {}  # script name: (a marker of its old command line, why it is not checked yet)
DEFINERS = ("define_config_file", "mark_flag_as_required", "mark_flags_as_required")


def _source(name: str) -> str:
  return (ROOT / "experiments" / name).read_text()


def _pending(name: str) -> str:
  """Why ``name`` is not checked yet, or ``""``."""
  marker, why = PENDING.get(name, (None, ""))
  return why if marker and marker in _source(name) else ""


def script_flags(name: str):
  """``[(flag name, is boolean)]`` of every flag the script defines, from its source."""
  out = []
  for node in ast.walk(ast.parse(_source(name))):
    if not isinstance(node, ast.Call):
      continue
    func = getattr(node.func, "attr", getattr(node.func, "id", ""))
    if (func.startswith("DEFINE_") or func == "define_config_file") and node.args:
      out.append((node.args[0].value, func in ("DEFINE_boolean", "DEFINE_bool")))
  return out


def test_scripts_are_found():
  assert {"predict.py", "build_dataset.py", "benchmark.py", "scaling.py"} <= set(SCRIPTS)


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_script_uses_the_shared_convention(name):
  if _pending(name):
    pytest.xfail(_pending(name))
  source = _source(name)
  assert "import argparse" not in source and "app.run(" not in source
  assert "flags.FLAGS" not in source, "flags go on the FlagValues cli.parse_flags passes"
  assert "cli.parse_flags(define_flags, argv, __doc__" in source
  assert source.rstrip().endswith('if __name__ == "__main__":\n  cli.run(main)')
  assert script_flags(name), "no flags found"
  for node in ast.walk(ast.parse(source)):
    if isinstance(node, ast.Call):
      func = getattr(node.func, "attr", getattr(node.func, "id", ""))
      if func.startswith("DEFINE_") or func in DEFINERS:
        assert "flag_values" in {k.arg for k in node.keywords}, (name, node.lineno)


def _run_help(name: str, arg: str = "--help") -> subprocess.CompletedProcess:
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
             JAX_PLATFORMS="cpu")
  return subprocess.run([sys.executable, f"experiments/{name}", arg], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture(scope="module")
def help_outputs():
  """``--help`` of every checked script, two processes at a time (torch and JAX import slowly)."""
  names = [n for n in SCRIPTS if not _pending(n)]
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    return dict(zip(names, pool.map(_run_help, names)))


@pytest.mark.parametrize("name", SCRIPTS)
def test_help_lists_every_flag_and_exits_0(name, help_outputs):
  if _pending(name):
    pytest.xfail(_pending(name))
  proc = help_outputs[name]
  assert proc.returncode == 0, proc.stderr[-2000:]
  doc = ast.get_docstring(ast.parse(_source(name)))
  assert proc.stdout.startswith(doc.splitlines()[0])
  for flag, boolean in script_flags(name):
    listed = rf"--\[no\]{flag}:" if boolean else rf"--{flag}:"
    assert re.search(rf"^\s+{listed}", proc.stdout, re.M), f"--{flag} is not in {name} --help"


def test_dash_h_is_help_too():
  proc = _run_help("build_dataset.py", "-h")
  assert proc.returncode == 0, proc.stderr
  assert "KIND one of" in proc.stdout and "--raw_dir:" in proc.stdout


# ---------------------------------------------------------------------------- cli.parse_flags


def _define(fv):
  flags.DEFINE_string("output", None, "where", required=True, flag_values=fv)
  flags.DEFINE_integer("steps", 3, "timed calls", flag_values=fv)
  flags.DEFINE_boolean("dry", False, "tiny sizes", flag_values=fv)
  flags.DEFINE_list("gaps", ["1", "2"], "comma-separated", flag_values=fv)
  flags.DEFINE_multi_string("split", [], "NAME=FILE", flag_values=fv)
  flags.DEFINE_enum("size", None, ("small", "large"), "the size", flag_values=fv)


def test_parse_flags_values_and_spellings():
  args = cli.parse_flags(_define, ["--output", "o", "--steps=4", "--dry", "--gaps", "1,2.5",
                                   "--split", "train=a,b", "--split=test=c", "--size", "large"])
  assert vars(args) == {"output": "o", "steps": 4, "dry": True, "gaps": ["1", "2.5"],
                        "split": ["train=a,b", "test=c"], "size": "large"}
  # A fresh FlagValues each call: nothing carries over from the last parse.
  args = cli.parse_flags(_define, ["--output=x", "--nodry"])
  assert (args.steps, args.dry, args.gaps, args.split) == (3, False, ["1", "2"], [])
  assert args.size is None
  args = cli.parse_flags(_define, ["kitti", "--output=x"], positional=("kind",))
  assert args.kind == "kitti" and args.output == "x"


@pytest.mark.parametrize("argv, message", [
    ([], r"^--output is required \(--help lists the flags\)$"),
    (["--output=o", "--step=2"], r"unknown flag --step; did you mean --steps\?"),
    (["--output=o", "--steps=two"], r"--steps=two: invalid literal for int"),
    (["--output=o", "--size=medium"], r"value should be one of <small\|large>"),
    (["--output=o", "extra"], r"expected no positional arguments, got \['extra'\]"),
])
def test_parse_flags_errors_are_usage_errors(argv, message):
  with pytest.raises(cli.UsageError, match=message):
    cli.parse_flags(_define, argv)


def test_help_prints_usage_and_flags_and_exits_0(capsys):
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(_define, ["--steps=x", "-h"], "Does a thing.\n\n  tool.py --output DIR\n")
  assert e.value.code == 0
  out = capsys.readouterr().out
  assert out.startswith("Does a thing.\n\n  tool.py --output DIR\n\nflags:\n")
  for listed in ("--output: where", "--steps: timed calls", "--[no]dry: tiny sizes", "--gaps:",
                 "--split:", "--size: <small|large>: the size"):
    assert listed in out
  # After "--" it is an argument, not the help.
  args = cli.parse_flags(_define, ["--output=o", "--", "-h"], positional=("kind",))
  assert args.kind == "-h"


def test_run_exits_with_mains_status_and_one_error_line(capsys):
  for result, status in ((None, 0), ({"rows": []}, 0), (0, 0), (3, 3)):
    with pytest.raises(SystemExit) as e:
      cli.run(lambda argv, r=result: r, [])
    assert e.value.code == status

  def main(argv):
    cli.parse_flags(_define, argv)

  with pytest.raises(SystemExit) as e:
    cli.run(main, ["--output=o", "--bogus"])
  assert e.value.code == 1
  assert capsys.readouterr().err == "error: unknown flag --bogus (--help lists the flags)\n"


def test_a_script_loads_and_parses_again_in_one_process():
  for _ in range(2):  # global FLAGS would raise DuplicateFlagError on the second load
    script = experiment_scripts.load("build_dataset")
    args = cli.parse_flags(script.define_flags, ["folder", "--split", "train=a,b", "--stride=2"],
                           positional=("kind",))
    assert (args.kind, args.split, args.stride) == ("folder", ["train=a,b"], 2)


def test_config_overrides_come_from_the_argv_given(monkeypatch):
  script = experiment_scripts.load("benchmark")
  default = cli.parse_flags(script.define_flags, []).config
  # Any integer field of the config (their names are the configs' business, not this test's).
  field, value = next((k, v) for k, v in cli.config_fields(default).items()
                      if isinstance(v, int) and not isinstance(v, bool))
  monkeypatch.setattr(sys, "argv", ["pytest", f"--config.{field}={value + 2}"])  # not parsed
  for _ in range(2):
    script = experiment_scripts.load("benchmark")
    args = cli.parse_flags(script.define_flags, [f"--config.{field}={value + 1}", "--mode",
                                                 "single"])
    assert (cli.config_fields(args.config)[field], args.mode) == (value + 1, "single")
    assert cli.config_fields(cli.parse_flags(script.define_flags, []).config)[field] == value
  assert sys.argv == ["pytest", f"--config.{field}={value + 2}"]
  with pytest.raises(cli.UsageError, match=rf"--config\.{field}x: the config has no field "
                                           rf"'{field}x'; the closest are --config\.{field}"):
    cli.parse_flags(script.define_flags, [f"--config.{field}x=1"])
  with pytest.raises(cli.UsageError, match="no config file 'configs/nope.py'"):
    cli.parse_flags(script.define_flags, ["--config=configs/nope.py"])
