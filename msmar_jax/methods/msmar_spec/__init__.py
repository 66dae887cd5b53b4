"""MSMAR exactly as docs/method.md 3.4 specifies its recovery stage: no behaviour-cloning
term (recovery.bc_weight = 0), the spec's uniform random warm-up actions (recovery_demo =
"random"), no closing term and no danger term, stage 3 against the training evader
(recovery_evader = "train"), on the spec's curriculum (level_obstacles =
[]: envs.CURRICULUM's 2, 4, 8, 12 obstacles), so the effect of the default's departures is
a row of its own. Stage 1 is MSMAR's and shared with it (same keys, same stage, so also
the stage-1 departures every method shares: the lead-pursuit warm-up and
`pursuit_bc_weight`; the spec's stage 1 is `--set pursuit_demo="random" --set
pursuit_bc_weight=0`); stage 2 is the spec's discriminator, an MLP over the flat
observation (`disc.encoder = "none"`; MSMAR's default encodes the obstacle slots with
attention, a departure), on the spec's curriculum (shared with any MSMAR run given
`level_obstacles=[]` and `disc.encoder=none`).

The method's `overlay` sets those values over the config file and its profile
(the file's `bc_weight = 0.4` is the default method's); `--set` still wins, and then the
run is no longer the spec's."""

from __future__ import annotations

import dataclasses

from msmar_jax.methods.base import Entry
from msmar_jax.methods.msmar import METHOD as MSMAR

NAME = "msmar_spec"
OVERLAY = {"recovery": {"bc_weight": 0.0, "closing_weight": 0.0, "danger_weight": 0.0,
                         "capture_bonus": 0.0, "residual": 0.0},
           "recovery_demo": "random", "level_obstacles": [],
           "recovery_evader": "train",
           "disc": {"encoder": "none"}}  # fmt: skip


def entries(cfg) -> tuple[Entry, ...]:
    return (Entry(NAME, "msmar_spec (docs/method.md 3.4: no bc, random warm-up)",
                  tables=("table1", "table2")),)  # fmt: skip


METHOD = dataclasses.replace(MSMAR, name=NAME, overlay=OVERLAY, entries=entries)
