"""Command lines of the dataset generators: the suite's config dataclass, parsed by draccus.

``datasets_scripts/make_metaworld_dataset.py`` and ``make_adroit_dataset.py`` parse their config
class directly, the way LeRobot's own scripts do (``lerobot.configs.parser.wrap`` is
``draccus.parse`` over ``sys.argv``): one flag per dataclass field, spelt as the field
(``--episodes_per_task=10``, ``--with_image=true``, ``--geometry_params.eps=0.04``,
``--mppi.num_samples=8``), lists as ``--tasks='[door,pen]'`` (or the comma form
``--tasks=door,pen`` where the config accepts a string), ``null`` for None, and
``--config_path=FILE.yaml`` for a file of the same keys. A field added to the config is a flag
at once; there is no second list of options to keep in step.

Errors: an unknown flag or a bad choice ends the program through argparse (usage and the
problem on stderr, exit status 2); an undecodable value or one the config's ``__post_init__``
refuses is raised as a ValueError carrying that check's own message. :func:`run_generator` is
both scripts' ``main``: exit status 0 done, 2 bad settings or a refused output (``error: ...`` on
stderr), 130 interrupted (rerun with ``--resume=true``).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import draccus
import yaml
from draccus.utils import DecodingError, ParsingError

T = TypeVar("T")


def parse_config(config_class: type[T], argv: Sequence[str] | None = None) -> T:
    """``config_class`` from ``argv`` (default ``sys.argv[1:]``) with draccus (module docstring).

    Raises:
        ValueError: a value draccus cannot decode into its field's type (the field named), a
            value that is not YAML (draccus reads every value as YAML: ``[door`` is refused), a
            missing required field, or a check of the config's ``__post_init__`` (its message).
        SystemExit: status 2 for an unknown flag or a bad choice (argparse prints the usage);
            status 0 after ``--help``.
    """
    try:
        return draccus.parse(config_class=config_class, args=None if argv is None else list(argv))
    except DecodingError as err:
        raise ValueError(str(err)) from err
    except yaml.YAMLError as err:
        raise ValueError(
            f"a flag's value is not valid YAML (lists are [a,b]; quote a string that starts with '[' or '{{'): "
            f"{' '.join(str(err).split())}"
        ) from err
    except ParsingError as err:
        # draccus wraps what __post_init__ raised ("Couldn't instantiate class ..."): surface it.
        cause = err.__cause__
        while isinstance(cause, ParsingError) and cause.__cause__ is not None:
            cause = cause.__cause__
        raise ValueError(str(cause) if cause is not None else str(err)) from err


def config_args(values: dict[str, Any]) -> list[str]:
    """The command-line flags that :func:`parse_config` reads back as ``values``.

    ``values`` maps field names (dotted for nested dataclasses: ``"mppi.num_samples"``) to
    values: ``--name=value`` each, booleans as ``true``/``false``, None as ``null``, lists and
    tuples as ``[a,b]``, anything else by ``str``. Order is kept.
    """
    return [f"--{name}={cli_value(value)}" for name, value in values.items()]


def cli_value(value: Any) -> str:
    """One draccus flag value: booleans true / false, None null, sequences [a,b], else str."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(cli_value(v) for v in value) + "]"
    return str(value)


def run_generator(
    config_class: type[T],
    generate: Callable[[Any], Any],
    argv: Sequence[str] | None = None,
    task_configs: Callable[[T], Sequence[Any]] = lambda config: [config],
) -> int:
    """A dataset script's ``main``: parse ``config_class``, run ``generate`` on each of
    ``task_configs(config)`` (one dataset each) and print its report table. Returns the exit
    status (module docstring); ``generate`` uploads when the config says ``push_to_hub``."""
    from lerobot_geodiff.data.generator import DatasetGenerationError

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    output = None
    try:
        config = parse_config(config_class, argv)
        output = config.output
        for dataset_config in task_configs(config):
            print(generate(dataset_config).table())
            if dataset_config.push_to_hub:
                print(f"pushed {dataset_config.output} to https://huggingface.co/datasets/{dataset_config.repo_id}")
    except (ValueError, DatasetGenerationError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Recorded episodes are saved atomically in the work directory; nothing finished is lost.
        print(f"interrupted: rerun the same command with --resume=true to continue ({output}).", file=sys.stderr)
        return 130
    return 0
