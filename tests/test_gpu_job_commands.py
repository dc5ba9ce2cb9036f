"""Every `python -m ...` command of experiments/gpu_jobs/*.sh parses with its module's CLI.

A device call costs minutes of a 30-minute budget; an argument its script misspells would
spend them on an argparse error. Each command is run through the module's ``main`` up to its
``parse_args``, which is stopped there: nothing is computed.
"""
import argparse
import importlib
import re
import shlex
from pathlib import Path

import pytest

JOBS = Path(__file__).resolve().parents[1] / "experiments" / "gpu_jobs"
COMMAND = re.compile(r"python3? -m ((?:benchmarks|experiments)\.\w+)(.*)")
LOOP = re.compile(r"for (\w+) in ([^;]+); do")
VALUES = {"mins": "9", "limit": "540"}  # shell variables of the scripts that end up in arguments


class Parsed(Exception):
    """Raised in place of returning from ``parse_args``: the command parsed."""


def _lines(script: Path) -> list[str]:
    return script.read_text().replace("\\\n", " ").splitlines()


def _commands(script: Path) -> list[tuple[str, list[str]]]:
    """(module, argv) of each command, one per value of a ``for`` loop variable it uses."""
    lines = _lines(script)
    loops = {m[1]: shlex.split(m[2]) for line in lines for m in LOOP.finditer(line)}
    out = []
    for line in lines:
        if line.lstrip().startswith("#") or not (m := COMMAND.search(line)):
            continue
        args = re.split(r"\s(?:\||2>|>|&&|;)|\)\s*$", m[2])[0].replace('"$@"', "")
        names = [v for v in re.findall(r"\$(\w+)", args) if v in loops] or [None]
        for value in loops.get(names[0], [None]):
            text = args if value is None else args.replace(f"${names[0]}", value)
            text = re.sub(r"\$(\w+)", lambda v: VALUES.get(v[1], v[0]), text)
            out.append((m[1], shlex.split(text)))
    return out


CASES = [(s.name, mod, argv) for s in sorted(JOBS.glob("*.sh")) for mod, argv in _commands(s)]


def test_the_scripts_hold_commands_to_check():
    names = {name for name, _, _ in CASES}
    assert {"j5_main.sh", "j17_collect_tick.sh", "j20_collection_envs.sh", "j21_update_micro.sh",
            "j22_reduce_attention.sh", "j24_update_phase.sh"} <= names
    assert ("j22_reduce_attention.sh", "benchmarks.collect_tick",
            ["--preset", "paper", "--policy", "pretrained:navdp_small", "--precision", "tf32-reduce"]) in CASES


@pytest.mark.parametrize("script, module, argv", CASES, ids=[f"{s}:{m}:{i}" for i, (s, m, _) in enumerate(CASES)])
def test_a_job_command_parses(monkeypatch, script, module, argv):
    assert not [a for a in argv if "$" in a], f"{script}: unresolved shell variable in {argv}"

    def parse_args(self, args=None, namespace=None):
        parsed = original(self, args, namespace)
        raise Parsed(parsed)

    original = argparse.ArgumentParser.parse_args
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_args)
    with pytest.raises(Parsed):
        importlib.import_module(module).main(argv)


def test_the_cache_priorities_name_functions_the_code_jits():
    """`pack_cache`'s program lists in env.sh (jax names a cache entry ``jit_NAME-...`` after
    the jitted function) name functions of the modules that jit them: a rename would silently
    send the next call's programs to the back of the cache."""
    env = (JOBS / "env.sh").read_text()
    names = {n for var in ("GRPO_PROGRAMS", "EVAL_PROGRAMS") for n in re.search(rf'{var}="([^"]+)"', env)[1].split()}
    where = {"jit_tick": "jaxnav/collect.py", "jit_scan_update": "jaxnav/update.py", "jit_score": "jaxnav/train.py",
             "jit_reset": "mjx_envs/wrappers.py", "jit_step": "jaxnav/evaluate.py",
             "jit_draw_part_noise": "jaxnav/evaluate.py"}
    assert names == set(where)
    root = JOBS.parents[1]
    for name, module in where.items():
        assert re.search(rf"def {name[4:]}\(", (root / module).read_text()), (name, module)
