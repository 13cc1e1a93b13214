"""Registered experiments: name (the ``experiment:`` value of a config) -> module path.

To add an experiment, add one line ``"<name>": "<module>",``; the module follows the contract of
[`runner`][experiments.runner].
"""

EXPERIMENTS: dict[str, str] = {
    "demo": "experiments.studies.demo",
    "appendix_a": "experiments.studies.appendix_a",
    "appendix_b": "experiments.studies.appendix_b",
    "fig1": "experiments.studies.fig1",
    "fig2": "experiments.studies.fig2",
    "bitflip_sensitivity": "experiments.studies.bitflip_sensitivity",
    "trust_region_sensitivity": "experiments.studies.trust_region_sensitivity",
    "bbob": "experiments.studies.bbob",
    "linear_policies": "experiments.studies.linear_policies",
}
"""Experiment name (the ``experiment:`` key of a config) -> importable module path."""
