"""The experiment kinds: the config sections each `experiment.kind` reads (unused sections in
a file are an error: they would be silently ignored). jax-free; the function each kind runs is
`experiments.runners.RUNNERS` (same names), imported only by `experiments.run`."""

import dataclasses

COMMON_SECTIONS = ("experiment", "demos", "model", "control", "rollout", "record", "verdict")


@dataclasses.dataclass(frozen=True)
class Kind:
  """An experiment kind: the config sections it reads."""
  sections: tuple[str, ...]


KINDS = {
    "quickstart": Kind(COMMON_SECTIONS + ("perturbation", "frames")),
    "paper": Kind(COMMON_SECTIONS + ("perturbation", "frames")),
    "sweep": Kind(COMMON_SECTIONS + ("sweep", "objective", "perturbation")),
    "tune": Kind(COMMON_SECTIONS + ("objective", "tune")),
}
