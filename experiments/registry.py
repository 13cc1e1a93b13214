"""Registered experiments: name (the ``experiment:`` value of a config) -> module path.

To add an experiment, append one line ``"<name>": "experiments.<module>",`` to the dict.
"""

EXPERIMENTS: dict[str, str] = {
    "demo": "experiments.demo",
    "appendix_a": "experiments.appendix_a",
    "appendix_b": "experiments.appendix_b",
    "fig1": "experiments.fig1",
    "fig2": "experiments.fig2",
}
