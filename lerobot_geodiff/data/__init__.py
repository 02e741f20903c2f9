"""Expert-demonstration datasets for GeoDiff (paper Sec. IV, Table I).

- :mod:`lerobot_geodiff.data.metaworld_demos`: Meta-World scripted demos with point clouds, written
  as a LeRobotDataset v3 with ``meta/geodiff.json`` (schema documented there).
- :mod:`lerobot_geodiff.data.adroit_dataset`: Adroit MPPI-expert demos, one dataset per task.
- :mod:`lerobot_geodiff.data.selection`: which N of the 5N rollouts to keep.
- :mod:`lerobot_geodiff.data.cli`: the dataset scripts' command lines (the config dataclasses,
  parsed with draccus).
"""

from lerobot_geodiff.data.metaworld_demos import (
    DatasetGenerationError,
    DemoGenerationConfig,
    GenerationReport,
    dataset_features,
    generate_metaworld_dataset,
    load_geodiff_meta,
    push_dataset_to_hub,
)
from lerobot_geodiff.data.selection import coverage_report, greedy_coverage_selection

__all__ = [
    "DatasetGenerationError",
    "DemoGenerationConfig",
    "GenerationReport",
    "coverage_report",
    "dataset_features",
    "generate_metaworld_dataset",
    "greedy_coverage_selection",
    "load_geodiff_meta",
    "push_dataset_to_hub",
]
