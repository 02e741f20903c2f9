"""Benchmark harness: GeoDiff vs LeRobot's Diffusion Policy vs a DP3-style baseline and the paper's
ablations, trained with ``lerobot-train`` and evaluated with lerobot-eval's rollout on the same
demos, seeds and episodes (``benchmarks/run_benchmark.py`` is the command line).

Modules: :mod:`.profiles` (tiny / tiny-adroit / smoke / quick / paper), :mod:`.methods` (what each method trains and how
it is evaluated), :mod:`.runner` (stages and caching), :mod:`.evaluate_job` (one evaluation
process), :mod:`.report` (results.json, results.md), :mod:`.plots` (PNGs), :mod:`.paper` (the
paper's numbers), :mod:`.records` (export / import of the records), :mod:`.provenance` (commit and
machine of a run), :mod:`.jsonio` (the JSON reader). The rollout metrics live in :mod:`lerobot_geodiff.evaluation`.
"""

from benchmarks.harness.methods import METHODS, Method
from benchmarks.harness.profiles import PROFILES, Profile, get_profile

__all__ = ["METHODS", "Method", "PROFILES", "Profile", "get_profile"]
