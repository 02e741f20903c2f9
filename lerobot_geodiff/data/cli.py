"""Command lines of the dataset generators: the suite's config dataclass, parsed by draccus.

``datasets_scripts/make_metaworld_dataset.py`` and ``make_adroit_dataset.py`` parse their config
class directly, the way LeRobot's own scripts do (``lerobot.configs.parser.wrap`` is
``draccus.parse`` over ``sys.argv``): one flag per dataclass field, spelt as the field
(``--episodes_per_task=10``, ``--with_image=true``, ``--geometry_params.eps=0.04``,
``--mppi.num_samples=8``), lists as ``--tasks='[door,pen]'`` (or the comma form
``--tasks=door,pen`` where the config accepts a string), ``null`` for None, and
``--config_path=FILE.yaml`` for a file of the same keys. A field added to the config is a flag
at once; there is no second list of options to keep in step.

Errors: an unknown flag or an undecodable value ends the program through argparse (usage and the
problem on stderr, exit status 2); a value the config's ``__post_init__`` refuses is raised as a
ValueError carrying that check's own message.
"""

from __future__ import annotations

from collections.abc import Sequence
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
    return [f"--{name}={_format_value(value)}" for name, value in values.items()]


def _format_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_format_value(v) for v in value) + "]"
    return str(value)
