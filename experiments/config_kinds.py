"""The experiment kinds: which function runs each `experiment.kind`, and the config sections
it reads (unused sections in a file are an error: they would be silently ignored)."""

import dataclasses

COMMON_SECTIONS = ("experiment", "demos", "model", "control", "rollout", "record", "verdict")


@dataclasses.dataclass(frozen=True)
class Kind:
  """An experiment kind: `run` as 'module:function' (`run(ctx, out_dir, recorder, progress)`,
  ctx the resolved `experiments.pipeline.Context`) and the config sections it reads."""
  run: str
  sections: tuple[str, ...]


KINDS = {
    "quickstart": Kind("experiments.reproduce:run", COMMON_SECTIONS + ("perturbation",
                                                                       "frames")),
    "paper": Kind("experiments.reproduce:run", COMMON_SECTIONS + ("perturbation", "frames")),
    "sweep": Kind("experiments.sweep:run", COMMON_SECTIONS + ("sweep", "objective",
                                                          "perturbation")),
    "tune": Kind("experiments.tune:run", COMMON_SECTIONS + ("objective", "tune")),
}
