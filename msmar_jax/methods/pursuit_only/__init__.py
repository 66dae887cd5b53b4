"""The pursuit-only baseline (DESIGN.md §3.6): MSMAR's stage-1 pursuit policy alone, in the
obstacle scenario. Its one stage is MSMAR's stage 1 (shared: same config keys, same
stage), so `msmar reproduce` never trains it twice."""

from __future__ import annotations

from envs import reference
from msmar_jax.methods.base import Method, Policy, Probe
from msmar_jax.methods.msmar import switch
from msmar_jax.methods.msmar.config import PipelineConfig, migrate
from msmar_jax.methods.msmar.pursuit import PursuitStage

NAME = "pursuit_only"


def _pursuit_evaders(cfg) -> tuple[str, ...]:
    return cfg.eval_pursuit_evaders


METHOD = Method(
    name=NAME,
    config=PipelineConfig,
    stages=(PursuitStage(),),
    policies={"pursuit": Policy(NAME, switch.pursuit_only, ("pursuit",))},
    policy_hyper=lambda cfg: {},
    probes=(
        Probe(
            key="pursuit_scenario",
            policy="pursuit",
            scenario="pursuit",
            evaders=_pursuit_evaders,
            reference=reference.lead_pursuit,
            label="pursuit_policy",
            reference_label="lead_pursuit_reference",
        ),
    ),  # fmt: skip
    migrate=migrate,
)
