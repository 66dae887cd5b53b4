"""`msmar bench pipeline`'s plan (the trainings of `msmar reproduce all`, grouped as its
sweep groups them) against the config's own numbers, and its projection against a hand
computation. The timing itself is the benchmark's (never a test's)."""

from __future__ import annotations

import tomllib

from msmar_jax.cli import DEFAULT_CONFIG, bench_pipeline


def test_the_plan_is_the_reproductions_trainings_shared_as_the_sweep_shares_them():
    groups = bench_pipeline.plan(DEFAULT_CONFIG, "full", 8, "all")
    full = tomllib.loads(DEFAULT_CONFIG.read_text())
    full = {**full, **full.get("profiles", {}).get("full", {})}
    by_stage: dict[str, list] = {}
    for g in groups:
        by_stage.setdefault(g["stage"], []).append(g)
        assert g["runs"] == 8  # one training per seed in every group
    # stage 1 is one training per seed for every entry of every method
    (pursuit,) = by_stage["pursuit"]
    assert pursuit["blocks"] == [[False, full["pursuit_warmup_chunks"]],
                                 [True, full["pursuit_chunks"]]]  # fmt: skip
    assert {"msmar", "negative_reward", "primal_dual", "msmar_spec"} <= set(pursuit["entries"])
    # stage 2: horizon 15 shared by every n = 15 variant, n = 1 by the single-step ones
    disc = {tuple(g["entries"]) for g in by_stage["disc"]}
    assert ("attention_n1", "mlp_n1") in disc
    assert any({"msmar", "mlp_n15", "lstm_n15", "rnn_n15"} <= set(d) for d in disc)
    # stage 3: one group per recovery variant, each with its warm-up and level blocks
    msmar = next(g for g in by_stage["recovery"] if g["entries"] == ["msmar"])
    levels = len(full["levels"])
    assert msmar["blocks"] == [[False, full["recovery_warmup_chunks"]]] + [
        [True, full["recovery_chunks_per_level"]]] * levels  # fmt: skip
    assert {"lstm_n15", "rnn_n15", "mlp_n15", "no_curriculum"} <= {
        g["entries"][0] for g in by_stage["recovery"]}  # fmt: skip


def test_a_groups_projection_is_its_rounds_of_chunks_plus_its_compiles():
    group = {"runs": 3, "blocks": [[False, 4], [True, 20], [True, 20]]}
    timed = {"warmup": {"chunk_s": 0.5, "compile_s": 10.0},
             "learn": {"chunk_s": 1.0, "compile_s": 20.0}}  # fmt: skip
    # one run: 4 x 0.5 + 40 x 1.0 = 42 s; 3 runs on 2 devices: 2 rounds = 84 s; + 30 s
    assert bench_pipeline.project(group, timed, 2) == {
        "per_run_s": 42.0, "train_s": 84.0, "compile_s": 30.0, "total_s": 114.0}  # fmt: skip
    assert bench_pipeline.project(group, timed, 1)["total_s"] == 3 * 42.0 + 30.0
