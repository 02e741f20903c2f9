"""Every command in the README's ```bash blocks is a known entry point with known flags (nothing
is trained, generated or evaluated).

Rules, per command (continuation lines joined, comments dropped, ``&&`` splits, ``VAR=value``
prefixes skipped):

- ``make T``: ``T`` is a target of the Makefile.
- ``lerobot-train`` / ``lerobot-eval``: ``--policy.type`` names a registered policy and
  ``--env.type`` a registered env (after the plugin's import registered its own); every
  ``--a.b=v`` flag names a field: ``policy.*`` of the policy's config (GeoDiff's when the policy
  comes from ``--policy.path``, the checkpoints this README makes), ``env.*`` of the env's
  config, the rest of the pipeline config (``TrainPipelineConfig`` / ``EvalPipelineConfig``) and
  of the dataclasses its fields hold. ``--policy.path`` and ``--config_path`` are LeRobot's
  parser arguments.
- ``python -m M``: module ``M`` is importable; ``python SCRIPT ARGS``: SCRIPT exists and its own
  parser (``SCRIPT_PARSERS``) accepts ARGS.
- ``pip install -e ".[X]"``: extra ``X`` is declared in pyproject.toml.
- ``torchrun OPTS "$(which lerobot-train)" ARGS``: torchrun's own parser accepts OPTS, and ARGS
  are checked as a ``lerobot-train`` command.
- ``python3.12 -m venv DIR``, ``. DIR/bin/activate`` and ``export``: the shell's set-up.

A command of any other program fails the test: a new kind of command needs a rule here.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import re
import shlex
import tomllib
import typing
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
README = REPO_ROOT / "README.md"
LEROBOT_PARSER_ARGS = {"policy.path", "config_path"}


def readme_commands(text: str) -> list[list[str]]:
    """The commands of every ```bash block of ``text``, each as its shell words."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            while words:
                cut = words.index("&&") if "&&" in words else len(words)
                command, words = words[:cut], words[cut + 1:]
                while command and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", command[0]):
                    command = command[1:]
                if command:
                    commands.append(command)
    return commands


def _flags(args: list[str]) -> dict[str, str]:
    out = {}
    for arg in args:
        assert arg.startswith("--") and "=" in arg, f"not a --key=value flag: {arg!r}"
        key, value = arg[2:].split("=", 1)
        out[key] = value
    return out


def _field_type(config_class: type, name: str) -> type | None:
    """The type of field ``name`` of dataclass ``config_class`` (None for a non-dataclass value), or
    AssertionError when it has no such field."""
    fields = {f.name for f in dataclasses.fields(config_class)}
    assert name in fields, f"{config_class.__name__} has no field {name!r}"
    hint = typing.get_type_hints(config_class)[name]
    for candidate in (hint, *typing.get_args(hint)):
        if dataclasses.is_dataclass(candidate):
            return candidate
    return None


def _check_field_path(config_class: type, dotted: str) -> None:
    current: type | None = config_class
    for part in dotted.split("."):
        assert current is not None, f"--{dotted}: {part!r} is below a value that is not a config"
        current = _field_type(current, part)


def check_lerobot_command(program: str, args: list[str]) -> None:
    import lerobot_geodiff  # noqa: F401  (registers geodiff, metaworld_pc, adroit_pc)
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.envs.configs import EnvConfig

    from lerobot_geodiff.configuration_geodiff import GeodiffConfig

    flags = _flags(args)
    pipeline = {"lerobot-train": TrainPipelineConfig, "lerobot-eval": EvalPipelineConfig}[program]
    if "policy.type" in flags:
        policy_class = PreTrainedConfig.get_choice_class(flags["policy.type"])
    else:
        assert "policy.path" in flags or "config_path" in flags, f"{program} without a policy: {args}"
        policy_class = GeodiffConfig
    env_class = EnvConfig.get_choice_class(flags["env.type"]) if "env.type" in flags else None
    for key in flags:
        if key in LEROBOT_PARSER_ARGS or key in ("policy.type", "env.type"):
            continue
        head, _, rest = key.partition(".")
        if head == "policy":
            _check_field_path(policy_class, rest)
        elif head == "env":
            assert env_class is not None, f"--{key} without --env.type"
            _check_field_path(env_class, rest)
        else:
            _check_field_path(pipeline, key)


def _parse_config(module: str, name: str):
    def parse(argv: list[str]) -> None:
        from lerobot_geodiff.data.cli import parse_config

        parse_config(getattr(importlib.import_module(module), name), argv)

    return parse


def _argparse_of(script: str):
    def parse(argv: list[str]) -> None:
        spec = importlib.util.spec_from_file_location(Path(script).stem, REPO_ROOT / script)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        module.parse_args(argv)

    return parse



SCRIPT_PARSERS = {
    "datasets_scripts/make_metaworld_dataset.py": _parse_config("lerobot_geodiff.data", "DemoGenerationConfig"),
    "datasets_scripts/make_adroit_dataset.py": _parse_config("lerobot_geodiff.data.adroit_dataset", "AdroitDatasetsConfig"),
    "benchmarks/run_benchmark.py": _argparse_of("benchmarks/run_benchmark.py"),
    "benchmarks/plot_readme_figures.py": _argparse_of("benchmarks/plot_readme_figures.py"),
}


def makefile_targets() -> set[str]:
    text = (REPO_ROOT / "Makefile").read_text()
    return set(re.findall(r"^([A-Za-z][\w-]*):", text, flags=re.M))


def check_command(words: list[str]) -> None:
    program, args = words[0], words[1:]
    if program == "make":
        assert args and set(args) <= makefile_targets(), f"make target(s) {args} not in the Makefile"
    elif program in ("lerobot-train", "lerobot-eval"):
        check_lerobot_command(program, args)
    elif program == "torchrun":
        from torch.distributed.run import get_args_parser

        parsed = get_args_parser().parse_args(args)
        script = re.fullmatch(r"\$\(which (lerobot-train|lerobot-eval)\)", parsed.training_script)
        assert script, f"torchrun runs {parsed.training_script!r}, not \"$(which lerobot-train)\""
        check_lerobot_command(script.group(1), parsed.training_script_args)
    elif program == "python3.12" and args[:2] == ["-m", "venv"]:
        assert len(args) == 3
    elif program in (".", "source"):
        assert args and args[0].endswith("/bin/activate"), words
    elif program == "export":
        assert all(re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S+", a) for a in args), words
    elif program == "pip":
        assert args[:2] == ["install", "-e"] and len(args) == 3, words
        extras = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", args[2])
        assert extras, f"pip installs {args[2]!r}, not this checkout"
        declared = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
        for extra in (extras.group(1) or "").split(","):
            assert not extra or extra in declared, f"extra [{extra}] is not in pyproject.toml"
    elif program == "python":
        if args[0] == "-m":
            assert importlib.util.find_spec(args[1]) is not None, f"no module {args[1]}"
        else:
            script = args[0]
            assert (REPO_ROOT / script).is_file(), f"no script {script}"
            assert script in SCRIPT_PARSERS, f"{script}: no parser known to this test"
            SCRIPT_PARSERS[script](args[1:])
    else:
        raise AssertionError(f"the README runs {program!r}, which this test has no rule for: {words}")


COMMANDS = readme_commands(README.read_text())


def test_readme_shows_the_commands_a_newcomer_needs():
    programs = [" ".join(c[:2]) if c[0] == "make" else c[0] for c in COMMANDS]
    for needed in ("make demo", "make test", "lerobot-train", "lerobot-eval"):
        assert needed in programs, f"the README shows no `{needed}`"
    assert any("--policy.type=geodiff" in c for c in COMMANDS if c[0] == "lerobot-train")
    assert any("--policy.push_to_hub=true" in c for c in COMMANDS if c[0] == "lerobot-train")


@pytest.mark.parametrize("words", COMMANDS, ids=[" ".join(c)[:60] for c in COMMANDS])
def test_readme_command_is_a_known_entry_point(words):
    check_command(words)


@pytest.mark.parametrize("words, message", [
    (["make", "deploy"], "not in the Makefile"),
    (["lerobot-train", "--policy.type=geodif"], ""),
    (["lerobot-train", "--policy.type=geodiff", "--policy.num_candidate=5"], "no field 'num_candidate'"),
    (["lerobot-eval", "--policy.path=x", "--env.type=metaworld_pc", "--env.tsk=a"], "no field 'tsk'"),
    (["lerobot-train", "--policy.type=geodiff", "--dataset.repoid=a"], "no field 'repoid'"),
    (["python", "-m", "lerobot_geodiff.no_such_module"], "no module"),
    (["python", "datasets_scripts/make_metaworld_dataset.py", "--episodes=3"], ""),
    (["pip", "install", "-e", ".[docs]"], "extra [docs]"),
    (["curl", "x"], "no rule"),
    (["torchrun", "--nproc_per_node=2", "train.py"], "not \"$(which lerobot-train)\""),
    (["torchrun", "--nproc_per_node=2", "$(which lerobot-train)", "--policy.type=geodiff", "--batch_sze=2"], "batch_sze"),
])
def test_a_wrong_command_fails(words, message):
    with pytest.raises((AssertionError, SystemExit, ValueError, KeyError, LookupError)) as err:
        check_command(words)
    assert message in str(err.value)
