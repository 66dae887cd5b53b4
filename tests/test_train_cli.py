"""`msmar train / evaluate / render` end to end on a tiny run: exact resume after SIGKILL,
the NaN stop, damaged and mismatched checkpoints, the docs/interfaces.md JSON schema,
config errors."""

from __future__ import annotations

import json
import os
import pathlib
import platform
import signal
import subprocess
import sys
import time
import tomllib

import jax
import jsonschema
import numpy as np
import pytest

from msmar_jax import cli, methods
from msmar_jax.cli import train as train_cmd
from msmar_jax.runs import (
    checkpoint,
    config,
    evaluate,
    evaluate_stats,
    integrity,
    memory,
    run_io,
    spec,
    trainer,
)

METHOD = methods.get("msmar")

TINY = """
seeds = 2
chunk_steps = 8
checkpoint_every = 1
pursuit_warmup_chunks = 1
pursuit_chunks = 2
levels = [0, 1]
recovery_warmup_chunks = 1
recovery_chunks_per_level = 2
demo_horizon = 2
eval_episodes = 4
eval_pursuit_evaders = ["straight"]
pursuit_bc_weight = 0.0  # the recorded fixtures' stage 1 (the spec's loss); bc: test_learners
recovery_evader = "train"  # the recorded fixtures' stage 3 (flee alone); the mix: test_evader_mix

[pursuit]
actor_hidden = [16]
critic_hidden = [16]
batch_size = 16
buffer_capacity = 512
envs_per_seed = 4
updates_per_step = 1

[disc]
n_heads = 3
hidden = [16]
rollout_envs = 4
rollout_steps = 40
batch_size = 32
fit_steps = 20
encoder = "none"  # the recorded fixtures' discriminator (the attention one: test_discriminator*)

[recovery]
bc_weight = 0.0  # the cloned shield's compile time; bc is tested in test_learners
danger_weight = 0.0  # the recorded fixtures' stage 3; the danger term: test_learners

[recovery.ddpg]
actor_hidden = [16]
critic_hidden = [16]
batch_size = 16
buffer_capacity = 512
envs_per_seed = 4

[baseline]
critic_warmup_chunks = 1

[baseline.ddpg]  # the trained baselines' learner (msmar reproduce)
actor_hidden = [16]
critic_hidden = [16]
batch_size = 16
buffer_capacity = 512
envs_per_seed = 4

[profiles.nan]  # lr 1 and a 12-layer critic: Q overflows float32 in the first updates
pursuit_hyper = { actor_lr = 1.0, critic_lr = 1.0 }
pursuit = { critic_hidden = [256, 256, 256, 256, 256, 256, 256, 256, 256, 256, 256, 256] }
"""
TIMING = set(trainer.TIMING_KEYS)
SCHEMA = {
    "type": "object",
    "additionalProperties": False,
    "required": ["method", "seeds", "episodes", "metrics"],
    "properties": {
        "method": {"type": "string"},
        "seeds": {"type": "integer", "minimum": 1},
        "episodes": {"type": "integer", "minimum": 1},
        "metrics": {
            "type": "object",
            "additionalProperties": False,
            "required": list(evaluate_stats.METRICS),
            "patternProperties": {
                ".*": {
                    "type": "object",
                    "additionalProperties": False,
                    "required": ["mean", "ci95"],
                    "properties": {
                        "mean": {"type": ["number", "null"]},
                        "ci95": {
                            "type": "array",
                            "items": {"type": ["number", "null"]},
                            "minItems": 2,
                            "maxItems": 2,
                        },
                    },
                }
            },
        },
    },
}


def _train(work, out, *extra, config_file=True, **popen):
    root, env = work
    cmd = [sys.executable, "-m", "msmar_jax", "train", "--out", str(out)]
    if config_file:
        cmd.append(str(root / "tiny.toml"))
    return subprocess.Popen(
        [*cmd, *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        **popen,
    )  # fmt: skip


def _rows(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _finalised_steps(ckpt_dir: pathlib.Path) -> list[int]:
    if not ckpt_dir.exists():
        return []
    return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit())


def test_finished_run_has_every_file(finished):
    for name in ("config.toml", "metrics.jsonl", "metrics.csv", "evaluation.json"):
        assert (finished / name).is_file(), name
    assert list((finished / "tb").glob("events.out.tfevents.*"))
    rows = _rows(finished)
    assert [r["stage"] for r in rows] == ["pursuit"] * 3 + ["disc"] + ["recovery"] * 5 + [
        "evaluate"
    ]
    assert config.load(finished / "config.toml") == config.load(finished.parent / "tiny.toml")
    header = (finished / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"task", "stage", "env_steps", "success"} <= set(header)


def _assert_same_run(out, finished):
    """Bitwise the same metrics rows (timing aside), evaluation.json and params."""
    assert _rows(out) == _rows(finished)
    assert (out / "evaluation.json").read_text() == (finished / "evaluation.json").read_text()
    _, a = run_io.load_run(finished)
    _, b = run_io.load_run(out)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _wait_for_stage_3(proc, out) -> None:
    """Until the run in `out` has a checkpoint inside stage 3 (step 5 of the tiny run)."""
    deadline = time.time() + 600
    while not [s for s in _finalised_steps(out / "checkpoints") if s >= 5]:
        assert proc.poll() is None, proc.communicate()[1]
        assert time.time() < deadline
        time.sleep(0.05)


@pytest.mark.slow  # about 160 s; make test-slow (the sweep's kill -9 test stays in make test)
def test_resume_after_sigkill_is_bitwise_equal(work, finished):
    out = work[0] / "killed"
    proc = _train(work, out)
    _wait_for_stage_3(proc, out)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "evaluation.json").exists()
    resumed = _train(work, out, "--resume")
    _, stderr = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, stderr

    _assert_same_run(out, finished)


@pytest.mark.slow  # a second tiny run on 2 host devices (about 4 minutes); make test-slow
def test_the_default_devices_are_bitwise_one_device(work, finished):
    """`msmar train` without --devices shards its seeds over every host device (one per
    core, or MSMAR_DEVICES): the 2 seeds on 2 host devices give bitwise the rows, the
    evaluation and the params of the one-device run."""
    out = work[0] / "two_devices"
    root, env = work
    proc = _train((root, {**env, "MSMAR_DEVICES": "2"}), out)
    _, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr
    assert "2 seeds on 2 device(s)" in stderr
    _assert_same_run(out, finished)


@pytest.mark.slow  # a 3-seed tiny run, interrupted and resumed (about 5 minutes)
def test_padded_seeds_interrupted_resume_on_another_device_count(work, finished):
    """3 seeds on 2 host devices (one padding run copying seed 2), stopped by SIGINT in
    stage 3 and resumed on 1 device: the saved params hold the 3 real seeds only, and
    seeds 0 and 1 are bitwise those of the 2-seed one-device run (a run's numbers depend
    on its seed alone, docs/reliability.md)."""
    root, env = work
    out = root / "padded"
    proc = _train((root, {**env, "MSMAR_DEVICES": "2"}), out, "--seeds", "3")
    _wait_for_stage_3(proc, out)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 130, stderr
    assert "3 seeds on 2 device(s) (+1 padding)" in stderr
    resumed = _train((root, {**env, "MSMAR_DEVICES": "1"}), out, "--seeds", "3", "--resume")
    _, stderr = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, stderr
    _, three = run_io.load_run(out)
    _, two = run_io.load_run(finished)
    for x, y in zip(jax.tree.leaves(three), jax.tree.leaves(two), strict=True):
        assert x.shape[0] == 3
        np.testing.assert_array_equal(np.asarray(x)[:2], np.asarray(y))
    assert json.loads((out / "evaluation.json").read_text())["methods"][0]["seeds"] == 3


def test_more_devices_than_jax_sees_is_one_line(work, capsys):
    import jax as _jax

    have = len(_jax.devices())  # JAX has started here: --devices can no longer add any
    assert cli.main(["train", str(work[0] / "tiny.toml"), "--devices", str(have + 3),
                     "--out", str(work[0] / "many")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert f"--devices {have + 3}: JAX sees {have} device(s)" in err and "MSMAR_DEVICES" in err


def test_checkpoint_round_trip_restores_everything(tmp_path):
    cfg = config.resolve(tomllib.loads(TINY), "tiny")
    t = trainer.Trainer(cfg, tmp_path, progress=False)
    stage = METHOD.stage("pursuit")
    runner = spec.init(stage, cfg, t.runs)
    for learn in (False, True):
        fn = spec.chunk_fn(stage, cfg, learn, cfg.runs_axis)
        runner, _ = fn(runner, {}, t.runs.hyper, stage.env_params(cfg, None))
    state = {"pursuit_runner": runner}
    expected = jax.device_get(state)
    mngr = t.ckpt.manager()
    t.ckpt.save(mngr, 2, state, {"done": 2, "rows": [], "config": config.dumps(cfg)})
    restored, meta = t.restore(mngr, 2)
    assert meta["done"] == 2
    flat_a = jax.tree_util.tree_flatten_with_path(expected)[0]
    flat_b = jax.tree_util.tree_flatten_with_path(restored)[0]
    assert [p for p, _ in flat_a] == [p for p, _ in flat_b]
    for (path, x), (_, y) in zip(flat_a, flat_b, strict=True):
        assert np.asarray(y).dtype == np.asarray(x).dtype, path
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=str(path))
    # the optimiser state, the keys and the replay are among what came back
    names = " ".join(jax.tree_util.keystr(p) for p, _ in flat_b)
    for part in ("actor_opt_state", "critic_opt_state", ".key", "buffer"):
        assert part in names


def test_non_finite_loss_stops_with_exit_1_keeping_the_checkpoint(work):
    out = work[0] / "nan"
    proc = _train(work, out, "--profile", "nan")
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 1, stderr
    last = stderr.strip().splitlines()[-1]
    assert "non-finite" in last and "stage pursuit" in last and "Traceback" not in stderr
    steps = _finalised_steps(out / "checkpoints")
    assert steps == [1]  # the warm-up's checkpoint, nothing after it
    assert f"checkpoints/{steps[-1]}" in last
    t = trainer.Trainer(config.load(out / "config.toml"), out, progress=False)
    state, meta = t.restore(t.ckpt.manager(), 1)
    assert meta["done"] == 1
    assert bool(trainer._all_finite(state["pursuit_runner"].learner.actor_params))


def test_mismatched_and_damaged_checkpoints_name_the_file(work, finished, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(finished, run)
    toml = (run / "config.toml").read_text().replace("eval_episodes = 4", "eval_episodes = 5")
    (run / "config.toml").write_text(toml)
    proc = _train(work, run, "--resume", config_file=False)
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 1, stderr
    assert "another config" in stderr and str(run / "checkpoints") in stderr

    run2 = tmp_path / "damaged"  # every checkpoint damaged: an error, never a restart
    shutil.copytree(finished, run2)
    steps = _finalised_steps(run2 / "checkpoints")
    for step in steps:
        for f in (run2 / "checkpoints" / str(step) / "meta").rglob("*"):
            if f.is_file():
                f.write_bytes(b"\x00garbage")
    code, err = _cli(["train", "--resume", "--out", str(run2)])
    assert code == 1, err
    last = err.strip().splitlines()[-1]
    assert "no intact checkpoint" in last
    assert all(str(run2 / "checkpoints" / str(s)) in last for s in steps)
    assert "Traceback" not in err and _finalised_steps(run2 / "checkpoints") == steps


def test_a_second_train_into_a_run_dir_refuses(work, finished):
    code, err = _cli(["train", str(work[0] / "tiny.toml"), "--out", str(finished)])
    assert code == 2 and "--resume" in err


def _cli(argv, capsys=None):
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code
    if capsys is not None:
        return code, out.getvalue(), err.getvalue()
    return code, err.getvalue()


def test_evaluate_json_matches_the_schema(finished):
    code, out, err = _cli(["evaluate", str(finished), "--json", "--episodes", "3"], capsys=True)
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    record = json.loads(lines[0])
    jsonschema.validate(record, SCHEMA)
    assert record["method"] == "msmar" and record["seeds"] == 2 and record["episodes"] == 3

    code, out, _ = _cli(["evaluate", str(finished), "--json", "--policy", "pursuit"], True)
    record = json.loads(out)
    jsonschema.validate(record, SCHEMA)
    assert record["method"] == "pursuit_only"
    assert record["metrics"]["recovery_fraction"]["mean"] == 0.0
    evaluation = json.loads((finished / "evaluation.json").read_text())
    saved = {m["method"]: m for m in evaluation["methods"]}["pursuit_only"]
    for name in ("success_rate", "crash_rate", "safe_rate"):  # same keys, same numbers
        assert record["metrics"][name]["mean"] == pytest.approx(saved["metrics"][name]["mean"])


def test_render_writes_a_png(finished, tmp_path):
    out = tmp_path / "episode.png"
    code, stdout, err = _cli(
        ["render", str(finished), "--episode", "1", "--seed", "1", "--out", str(out)], True
    )
    assert code == 0, err
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    info = json.loads(stdout)
    assert info["episode"] == 1 and info["seed"] == 1 and info["steps"] >= 1
    # the discriminator's trade-off and calibration picture, beside it
    assert info["discriminator_file"] == str(tmp_path / "disc.png")
    assert (tmp_path / "disc.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((finished / "evaluation.json").read_text())["discriminator"]
    t = summary["trade_off"]
    assert len(t["epsilon"]) == len(t["false_alarm"]) and len(t["false_alarm"][0]) == 2
    assert all(0.0 <= f <= 1.0 for row in t["false_alarm"] for f in row)
    assert sum(summary["calibration"]["rows"]) > 0


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--set", "recovery.ddpg.bufer_capacity=9"], "did you mean 'buffer_capacity'"),
        (["--set", "seeds=0"], "seeds=0 must be >= 1"),
        (["--set", "recovery_hyper.gamma=1.5"], "gamma=1.5 must be in [0.0, 1.0)"),
        (["--set", "disc.encoder=atention"], "disc.encoder='atention' must be one of"),
        (["--set", "seeds"], "expected KEY=VALUE"),
        (["--set", "seeds=two"], "seeds='two' must be an integer"),
        (["--profile", "quik"], "did you mean 'quick'"),
        (["--method", "dqn"], "method='dqn' must be one of 'msmar'"),
        (["--seeds", "0"], "--seeds: 0 must be >= 1"),
    ],
)
def test_config_errors_exit_2_with_one_line(argv, needle, tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text(TINY + "\n[profiles.quick]\nseeds = 1\n")
    code, err = _cli(["train", str(toml), "--out", str(tmp_path / "run"), *argv])
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_missing_and_malformed_files_exit_2(tmp_path):
    code, err = _cli(["train", str(tmp_path / "nope.toml")])
    assert code == 2 and "nope.toml: config file not found" in err
    bad = tmp_path / "bad.toml"
    bad.write_text("seeds = [1,\n")
    code, err = _cli(["train", str(bad)])
    assert code == 2 and "bad.toml: not valid TOML" in err
    code, err = _cli(["evaluate", str(tmp_path)])
    assert code == 2 and "config.toml: not found" in err
    code, err = _cli(["train", "--resume", "--out", str(tmp_path / "none")])
    assert code == 2 and "config.toml: not found" in err


def test_a_subprocess_usage_error_has_no_traceback(work):
    root, env = work
    proc = subprocess.run(
        [sys.executable, "-m", "msmar_jax", "evaluate", str(root), "--policy", "shield"],
        env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "invalid choice" in proc.stderr


def _train_from(work, finished, out, setting):
    """A finished `--from` run with one `--set`: (its rows, the donor's rows, the index
    of the donor's discriminator row)."""
    proc = _train(work, out, "--from", str(finished), "--set", setting)
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    theirs = _rows(finished)
    return _rows(out), theirs, next(i for i, r in enumerate(theirs) if r["stage"] == "disc")


@pytest.mark.slow  # a stage-3 retraining: about 60 s; make test-slow
def test_from_reuses_stages_1_and_2_of_another_run(work, finished, tmp_path):
    out = tmp_path / "eps"
    mine, theirs, disc = _train_from(work, finished, out, "switch.epsilon=0.05")
    assert mine[: disc + 1] == theirs[: disc + 1]  # stages 1-2 copied, not retrained
    assert len(mine) == len(theirs)
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["epsilon"] == 0.05
    _, a = run_io.load_run(finished)
    _, b = run_io.load_run(out)
    np.testing.assert_array_equal(
        np.asarray(jax.tree.leaves(a["disc"])[0]), np.asarray(jax.tree.leaves(b["disc"])[0])
    )

    code, err = _cli(["train", str(work[0] / "tiny.toml"), "--from", str(finished),
                      "--set", "pursuit_chunks=3", "--out", str(tmp_path / "x")])  # fmt: skip
    assert code == 2 and "pursuit_chunks" in err and "--from needs them equal" in err


@pytest.mark.slow  # about 90 s; make test-slow (test_from_reuses_stages_1_and_2 stays in make test)
def test_from_with_another_discriminator_reuses_stage_1_only(work, finished, tmp_path):
    """Another discriminator learning rate (a stage-2 key; traced, so the donor's
    compiled chunks are reused from the cache): stage 1 copied, stages 2-3 trained anew.
    (That a shape key such as disc.n_heads splits the same way is test_sweep's.)"""
    out = tmp_path / "lr"
    mine, theirs, disc = _train_from(work, finished, out, "disc.lr=3e-3")
    assert mine[:disc] == theirs[:disc]  # stage 1 copied
    assert mine[disc]["stage"] == "disc" and mine[disc] != theirs[disc]  # stage 2 trained anew
    _, a = run_io.load_run(finished)
    _, b = run_io.load_run(out)
    for x, y in zip(jax.tree.leaves(a["pursuit"]), jax.tree.leaves(b["pursuit"]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    pairs = zip(jax.tree.leaves(a["disc"]), jax.tree.leaves(b["disc"]), strict=True)
    assert any(not np.array_equal(x, y) for x, y in pairs)


# ------------------------------------------------------------------ hardening (issue 14)


def _flip(path: pathlib.Path, n: int = 16) -> None:
    """Flip n bytes in the middle of a file (bit rot, a bad copy)."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    for i in range(min(n, len(data))):
        data[mid + i - n // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _largest_file(directory: pathlib.Path) -> pathlib.Path:
    return max((p for p in directory.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def test_flipped_bytes_in_a_checkpoint_fall_back_to_the_newest_intact(finished, tmp_path):
    import shutil

    run = tmp_path / "rot"
    shutil.copytree(finished, run)
    steps = _finalised_steps(run / "checkpoints")
    _flip(_largest_file(run / "checkpoints" / str(steps[-1]) / "state"))
    (run / "checkpoints" / str(steps[-1] + 5)).mkdir()  # an empty stray step directory
    (run / "evaluation.json").unlink()
    code, err = _cli(["train", "--resume", "--out", str(run)])
    assert code == 0, err
    ckpt = run / "checkpoints"
    assert f"skipped {ckpt / str(steps[-1] + 5)} (empty directory)" in err
    assert f"skipped {ckpt / str(steps[-1])} (state/" in err and "content hash" in err
    assert f"resuming from {ckpt / str(steps[-2])}" in err
    # the evaluation task was redone from the stage-3 end: the same result as before
    assert (run / "evaluation.json").read_text() == (finished / "evaluation.json").read_text()
    assert len(list((run / checkpoint.DAMAGED).iterdir())) == 2  # kept, not deleted
    assert steps[-1] in _finalised_steps(ckpt)  # the redone step saved again, intact
    assert integrity.problem(ckpt / str(steps[-1])) is None


def test_flipped_bytes_in_params_are_an_error_naming_the_file(finished, tmp_path):
    import shutil

    run = tmp_path / "params_rot"
    shutil.copytree(finished, run)
    _flip(_largest_file(run / "params" / "d"))
    code, err = _cli(["evaluate", str(run), "--episodes", "2"])
    assert code == 1, err
    assert f"{run / 'params'}: damaged" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(integrity.DamagedFile, match="does not match its content hash"):
        run_io.load_policy(run)


def test_one_writer_per_run_directory(work, finished, tmp_path):
    import shutil

    run = tmp_path / "locked"
    shutil.copytree(finished, run)
    with run_io.RunLock(run):  # another writer holds it
        code, err = _cli(["train", "--resume", "--out", str(run)])
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "in use by another writer" in err and f"pid {os.getpid()}" in err
    # a lock file left by a dead process (its flock went with it) does not block
    (run / run_io.LOCK_FILE).write_text("pid 999999999 on elsewhere: msmar train\n")
    code, err = _cli(["train", "--resume", "--out", str(run)])
    assert code == 0, err

    fresh = tmp_path / "two_at_once"  # two `msmar train --out SAME` processes
    first = _train(work, fresh)
    deadline = time.time() + 120
    while not (fresh / run_io.LOCK_FILE).exists() or not (fresh / run_io.LOCK_FILE).read_text():
        assert first.poll() is None and time.time() < deadline, first.communicate()[1]
        time.sleep(0.05)
    second = subprocess.run(
        [sys.executable, "-m", "msmar_jax", "train", str(work[0] / "tiny.toml"), "--out",
         str(fresh)], env=work[1], capture_output=True, text=True, check=False,
    )  # fmt: skip
    first.kill()
    first.wait()
    assert second.returncode == 2, second.stderr
    assert f"pid {first.pid}" in second.stderr and "Traceback" not in second.stderr


def _tiny(*sets: str):
    return config.resolve(tomllib.loads(TINY), "tiny", None, sets)


def test_memory_estimate_counts_the_allocated_runners():
    cfg = _tiny()
    runs = spec.RunSpec.of(METHOD, cfg)
    for name, ddpg_cfg in (("pursuit", cfg.pursuit), ("recovery", cfg.recovery.ddpg)):
        stage = METHOD.stage(name)
        runner = spec.init(stage, cfg, runs)  # real arrays
        allocated = sum(np.asarray(x).nbytes for x in jax.tree.leaves(runner))
        leaves = jax.tree.leaves(runner.buffer.items)
        item = sum(np.asarray(x).nbytes for x in leaves) // (cfg.seeds * leaves[0].shape[1])
        widths = sum(ddpg_cfg.actor_hidden) + sum(ddpg_cfg.critic_hidden)
        at_once = 1 if cfg.runs_axis == "map" else cfg.seeds  # map: one run's update at a time
        update = at_once * ddpg_cfg.batch_size * (item + 16 * widths)
        assert stage.memory(cfg, cfg.seeds) == allocated + update
        assert memory.estimate(cfg)[name] == allocated + update
    # the evaluation's rows: run_episodes' per-step rows are part of episode_bytes
    env = cfg.eval_env()
    keys = evaluate.eval_keys(3)
    rows = jax.eval_shape(
        lambda k: evaluate.run_episodes(
            env, env.params, lambda o, g: (o[:, :3] * 0, g > 0), k, 7, return_rows=True
        )[1],
        keys,
    )
    assert memory.tree_bytes(rows) == 3 * 7 * (3 + 3 * 4)


def test_memory_estimate_of_stage_2_bounds_what_xla_allocates():
    cfg = _tiny()
    captured, real_jit = {}, jax.jit

    def lowering_jit(fn, **kw):
        def call(*args):
            captured["m"] = real_jit(fn, **kw).lower(*args).compile().memory_analysis()
            raise StopIteration

        return call

    runs, stage = spec.RunSpec.of(METHOD, cfg), METHOD.stage("disc")
    actor = spec.init(METHOD.stage("pursuit"), cfg, runs).learner.actor_params
    runner = spec.init(stage, cfg, runs)
    import unittest.mock

    with (
        unittest.mock.patch.object(spec.jax, "jit", lowering_jit),
        pytest.raises(StopIteration),
    ):
        fn = spec.chunk_fn(stage, cfg, True, cfg.runs_axis)
        fn(runner, {"pursuit": actor}, runs.hyper, stage.env_params(cfg, None))
    m = captured["m"]
    xla = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
    assert xla <= stage.memory(cfg, cfg.seeds) <= 3 * xla


@pytest.mark.parametrize(
    "sets, part",
    [
        (["pursuit.buffer_capacity=200000000"], "pursuit"),
        (["disc.rollout_envs=60000", "disc.rollout_steps=50000"], "disc"),
    ],
)
def test_a_run_that_does_not_fit_is_refused_before_allocating(sets, part, tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text(TINY)
    argv = ["train", str(toml), "--out", str(tmp_path / "run")]
    code, err = _cli(argv + [a for s in sets for a in ("--set", s)])
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "needs" in err and "available" in err and f"({part}" in err
    assert not (tmp_path / "run").exists()
    # the default config at 120 seeds on a 24 GiB machine (the probe of issue 14 used 60
    # seeds; since the packed replay and the in-place runs axis 60 seeds need 12.3 GiB)
    cfg = config.load(trainer_default_config(), "full", ["seeds=120"])
    with pytest.raises(ValueError, match="needs .* GiB"):
        train_cmd.check_memory(cfg, available=24 * 2**30)
    train_cmd.check_memory(config.load(trainer_default_config(), "full"), 24 * 2**30)


def trainer_default_config():
    return train_cmd.DEFAULT_CONFIG


@pytest.mark.slow  # a second evaluation of the tiny run: about 20 s; make test-slow
def test_evaluation_in_blocks_equals_one_call(finished, monkeypatch):
    cfg, params = run_io.load_run(finished)
    hyper = spec.RunSpec.of(METHOD, cfg).hyper
    whole = evaluate.evaluate_policy(METHOD, cfg, params, hyper, "combined", episodes=5)
    monkeypatch.setattr(evaluate, "EVAL_BLOCK", 2)  # 3 blocks: 2 + 2 + 1 episodes
    blocks = evaluate.evaluate_policy(METHOD, cfg, params, hyper, "combined", episodes=5)
    assert run_io.json_safe(blocks) == run_io.json_safe(whole)  # NaN (no success) as None


def test_render_out_errors_are_one_line(finished, tmp_path):
    readonly = tmp_path / "ro"
    readonly.mkdir()
    readonly.chmod(0o500)
    for out, needle in ((tmp_path, "is a directory"), (readonly / "x.png", "not writable")):
        code, err = _cli(["render", str(finished), "--episode", "0", "--out", str(out)])
        if needle == "not writable" and os.access(readonly, os.W_OK):
            continue  # running as a user who may write anywhere (root)
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, err = _cli(["render", str(finished), "--out", str(blocker / "x.png")])
    assert code == 2 and "cannot create its folder" in err and len(err.splitlines()) == 1


def test_load_policy_checks_its_inputs_and_matches_the_trainer(finished):
    for seed in (1.5, "0", True, 2, -1):
        with pytest.raises(ValueError, match="seed"):
            run_io.load_policy(finished, seed=seed)
    act = run_io.load_policy(finished, seed=np.int64(1))
    cfg, params = run_io.load_run(finished)
    with pytest.raises(ValueError, match="last axis of 182"):
        act(np.zeros((2, 181), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        act(np.full((182,), np.nan, np.float32))
    # the same actions as the trainer's evaluation policy on real observations
    env = cfg.eval_env()
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 16))
    one = jax.tree.map(lambda a: a[1], params)
    policy = METHOD.policies["combined"]
    expected, _ = policy.act(cfg, one, METHOD.hyper(cfg), state.obs, state.metrics["g"])
    np.testing.assert_allclose(np.asarray(act(state.obs)), np.asarray(expected), atol=1e-6)


def test_truncated_checkpoints_give_one_line_without_asyncio_noise(work, finished, tmp_path):
    import shutil

    run = tmp_path / "truncated"
    shutil.copytree(finished, run)
    steps = _finalised_steps(run / "checkpoints")
    for step in steps:
        big = _largest_file(run / "checkpoints" / str(step) / "state")
        big.write_bytes(big.read_bytes()[:10])
    proc = _train(work, run, "--resume", config_file=False)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 1, stderr
    lines = stderr.strip().splitlines()
    assert "no intact checkpoint" in lines[-1] and "content hash" in lines[-1]
    assert "Traceback" not in stderr and "Event loop is closed" not in stderr


FIXTURES = pathlib.Path(__file__).parent / "fixtures"
RECORDS = {"avx512": "tiny_record.json", "avx2": "tiny_record_avx2.json"}  # by xla_setup.cpu_class


INTERVAL_KEYS = ("ci95", "interval")  # derived from the per-seed values, kept out of records
ADDED = ("trade_off", "calibration")  # the discriminator's held-out report (issue 12)
ROW_ADDED = ("onset_pursuit", "onset_recovery")  # stage 3's danger onsets by policy (issue 25)


def _without_intervals(tree):
    if isinstance(tree, dict):
        return {k: _without_intervals(v) for k, v in tree.items() if k not in INTERVAL_KEYS}
    if isinstance(tree, list):
        return [_without_intervals(v) for v in tree]
    return tree


def _assert_close(now, want, where="", rtol=1e-3, atol=1e-6, added=()):
    """Same structure, same non-floats, floats within rtol/atol (None for None); dict
    keys named in `added` may be in `now` only (fields added since `want`)."""
    if isinstance(want, dict):
        assert isinstance(now, dict), where
        assert sorted(k for k in now if k not in added or k in want) == sorted(want), where
        for k in want:
            _assert_close(now[k], want[k], f"{where}.{k}", rtol, atol, added)
    elif isinstance(want, list):
        assert isinstance(now, list) and len(now) == len(want), where
        for i, (x, y) in enumerate(zip(now, want, strict=True)):
            _assert_close(x, y, f"{where}[{i}]", rtol, atol, added)
    elif isinstance(want, float) and not isinstance(now, bool):
        assert isinstance(now, float | int), where
        assert abs(now - want) <= atol + rtol * abs(want), f"{where}: {now} vs {want}"
    else:
        assert now == want, f"{where}: {now!r} vs {want!r}"


def test_the_restructure_kept_the_numbers(finished):
    """Issue 9's proof that the move into core/methods/runs changed no behaviour: the
    tiny run recorded by the code before the move (tests/fixtures/tiny_before.json,
    commit 8fff51f, `python tests/fixtures/record.py RUN_DIR`, made before XLA's settings
    were pinned, so on the recording CPU's own code) has the same metrics rows (all 10,
    timing fields aside) and the same evaluation.json (each seed's aggregates and their
    means; the intervals are derived from them and changed by design in issue 12: rates
    keep theirs in [0, 1]; the discriminator's summary gained its trade-off and
    calibration; stage 3's rows its danger onsets by policy) as this run, to 1e-3
    relative: a change of behaviour (a wrong target, a different key) moves these
    numbers by far more."""
    now = _record(finished)
    before = json.loads((FIXTURES / "tiny_before.json").read_text())
    assert len(now["rows"]) == 10
    _assert_close(now["rows"], before["rows"], "rows", added=ROW_ADDED)
    _assert_close(_without_intervals(now["evaluation"]), _without_intervals(before["evaluation"]),
                  "evaluation", added=ADDED)  # fmt: skip
    # the rates' intervals stay in [0, 1] (issue 12), recovery_fraction's among them
    for m in now["evaluation"]["methods"]:
        for name, v in m["metrics"].items():
            if name != "success_time_s":
                assert 0.0 <= v["ci95"][0] <= v["mean"] <= v["ci95"][1] <= 1.0, name


def _record(run_dir) -> dict:
    sys.path.insert(0, str(FIXTURES))
    from record import record

    return record(run_dir)


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"),
                    reason="the bitwise guarantee is for x86-64 (docs/reliability.md)")  # fmt: skip
def test_the_tiny_run_is_bitwise_its_record_on_any_x86_64_cpu(finished):
    """docs/reliability.md's guarantee, checked on whatever machine runs the suite: with
    msmar_jax's pinned XLA settings (msmar_jax.xla_setup) and the pinned library versions,
    the tiny run's metrics rows, evaluation.json and each stage's params bytes (SHA-256)
    equal the record of this machine's CPU class exactly (`xla_setup.cpu_class`:
    tests/fixtures/tiny_record.json for AVX-512, made on an AMD EPYC with AVX-512 by
    `python experiments/determinism.py`, which also shows 1 or 2 cores, 1 or 2 host
    devices and a cold or warm compilation cache giving the same bits;
    tiny_record_avx2.json for AVX2 without AVX-512, made on an AMD EPYC of that class: the
    two classes give other last bits from the first learning chunk on). A jax, jaxlib,
    flax, optax or chex bump, or a deliberate change of the numbers, re-makes them:
    `python tests/fixtures/record.py --conditions RUN_DIR > tests/fixtures/FILE` on a
    machine of each class, with RUN_DIR a fresh `msmar train tests' tiny.toml`."""
    from msmar_jax import xla_setup

    here = xla_setup.describe()
    if not here["xla_pinned"]:
        pytest.skip("MSMAR_XLA_PIN=0: XLA's machine-dependent defaults, no bitwise record")
    name = RECORDS.get(here["cpu_class"])
    assert name is not None, (
        f"no bitwise record for CPU class {here['cpu_class']!r} (x86-64 without AVX2 is "
        "outside the guarantee, docs/reliability.md 6.1)"
    )
    want = json.loads((FIXTURES / name).read_text())
    for key in ("jax", "jaxlib", "cpu_class"):
        assert here[key] == want["conditions"][key], (
            f"{key} {here[key]} is not the record's {want['conditions'][key]}: re-make "
            f"tests/fixtures/{name} (this test's docstring)"
        )
    now = _record(finished)
    assert now["params_sha256"] == want["params_sha256"]
    assert now["evaluation"] == want["evaluation"]
    for i, (a, b) in enumerate(zip(now["rows"], want["rows"], strict=True)):
        assert a == b, f"row {i}"


def test_the_cpu_classes_records_agree_on_the_warm_up_and_differ_in_the_last_bits():
    """The two records are of the same run: equal where no learning step ran yet (stage
    1's warm-up chunks), and within float32 rounding of each other afterwards (the
    measured cross-class difference, docs/reliability.md 6.1); and the class is read
    from /proc/cpuinfo's flags."""
    from msmar_jax import xla_setup

    a, b = (json.loads((FIXTURES / n).read_text()) for n in RECORDS.values())
    assert a["rows"][:2] == b["rows"][:2] and a["rows"] != b["rows"]
    for ra, rb in zip(a["rows"], b["rows"], strict=True):
        for k, v in ra.items():
            if isinstance(v, float) and v:
                assert rb[k] == pytest.approx(v, rel=1e-3, abs=1e-5), k
    assert xla_setup.cpu_class("flags\t: fpu avx2 fma avx512f\n") == "avx512"
    assert xla_setup.cpu_class("flags\t: fpu sse4_2 avx avx2 fma\n") == "avx2"
    assert xla_setup.cpu_class("flags\t: fpu sse4_2 avx\n") == "other"


def test_thresholds_are_traced_one_compiled_call_for_all(finished, monkeypatch):
    """Issue 9 item 4: T thresholds x R seeds in one compiled evaluation (epsilon is a
    traced value); each threshold's numbers equal evaluating it alone, bitwise."""
    cfg, params = run_io.load_run(finished)
    hyper = spec.RunSpec.of(METHOD, cfg).hyper
    grid = [-0.5, cfg.switch.epsilon, 0.4]
    calls, real_jit = [], jax.jit

    def counting_jit(fn, **kw):
        calls.append(fn)
        return real_jit(fn, **kw)

    monkeypatch.setattr(evaluate.jax, "jit", counting_jit)
    together = evaluate.evaluate_thresholds(METHOD, cfg, params, hyper, grid, episodes=4)
    assert len(calls) == 1 and len(together) == 3 and all(len(t) == 2 for t in together)
    monkeypatch.setattr(evaluate.jax, "jit", real_jit)
    for eps, per_seed in zip(grid[:1], together[:1], strict=True):  # one recompile only
        eps_r = jax.numpy.full_like(hyper["switch"].epsilon, eps)
        alone = {**hyper, "switch": hyper["switch"].replace(epsilon=eps_r)}
        want = evaluate.evaluate_policy(METHOD, cfg, params, alone, "combined", episodes=4)
        assert run_io.json_safe(per_seed) == run_io.json_safe(want), eps
    default = evaluate.evaluate_policy(METHOD, cfg, params, hyper, "combined", episodes=4)
    assert run_io.json_safe(together[1]) == run_io.json_safe(default)
    fractions = [np.mean([s["recovery_fraction"] for s in t]) for t in together]
    assert fractions[0] >= fractions[1] >= fractions[2]  # a higher threshold switches less


@pytest.mark.slow  # about 90 s; make test-slow
def test_a_sweep_point_equals_msmar_train_of_its_config(work, finished):
    """`msmar sweep` of the one point that is the tiny config (its units go through the
    sweep's planner, results store and grouped trainer): bitwise the parameters of
    `msmar train`, every stage and seed."""
    from msmar_jax.runs import sweep_points, sweep_store

    root, env = work
    out = root / "sweep_one_point"
    cmd = [sys.executable, "-m", "msmar_jax", "sweep", str(root / "tiny.toml"), "--grid",
           "switch.epsilon=-0.1", "--seeds", "2", "--out", str(out), "--quiet"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg_train, params = run_io.load_run(finished)
    (point,) = sweep_points.resolve_points(
        root / "tiny.toml", None, [], [(("switch.epsilon", "-0.1"),)], 2
    )
    assert point.cfg == cfg_train
    for i, stage in enumerate(METHOD.stages):
        for seed in range(2):
            ident = sweep_store.identity(METHOD, point.cfg, seed, i)
            got = sweep_store.load_tree(out / "results" / stage.name / f"{ident}.msgpack",
                                   sweep_store.one_result(stage, point.cfg))  # fmt: skip
            want = jax.tree.map(lambda a, s=seed: np.asarray(a[s]), params[stage.name])
            for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
                np.testing.assert_array_equal(x, y)
    # and its test-key evaluation is msmar train's (the same keys, the same policy)
    r = json.loads((out / "sweep.json").read_text())
    train_eval = json.loads((finished / "evaluation.json").read_text())
    msmar = next(m for m in train_eval["methods"] if m["method"] == "msmar")
    assert run_io.json_safe(r["best"]["test"]["per_seed"]) == msmar["per_seed"]


@pytest.mark.slow  # seven evaluations: about 50 s; make test-slow
def test_generalisation_table_pairs_the_policies_per_condition(finished, tmp_path):
    """`msmar evaluate RUN --generalisation`: each condition's numbers are the run's two
    policies evaluated there on the same keys (a curriculum level changes them: level 0
    has 2 obstacles, the default `mixed` 12), the paired difference is the mean of the
    per-seed differences, every rate's interval lies in [0, 1], and the three files
    agree; bad conditions are one-line errors."""
    import csv

    from msmar_jax.runs import generalise

    argv = ["evaluate", str(finished), "--generalisation", "--conditions", "mixed/flee/0",
            "--episodes", "8", "--out", str(tmp_path / "gen")]  # fmt: skip
    code, stdout, err = _cli(argv, True)
    assert code == 0, err
    table = json.loads((tmp_path / "gen" / "generalisation.json").read_text())
    (row,) = table["conditions"]
    assert row["condition"] == "mixed level 0 / flee" and table["episodes"] == 8
    cfg, params = run_io.load_run(finished)
    hyper = spec.RunSpec.of(METHOD, cfg).hyper
    kw = {"episodes": 8, "scenario": "mixed", "evader": "flee"}
    for policy, key in (("pursuit", "pursuit_only"), ("combined", "msmar")):
        want = evaluate.evaluate_policy(METHOD, cfg, params, hyper, policy, level=0, **kw)
        assert row["per_seed"][key] == json.loads(json.dumps(run_io.json_safe(want)))
    default = evaluate.evaluate_policy(METHOD, cfg, params, hyper, "pursuit", **kw)
    assert default != row["per_seed"]["pursuit_only"]  # the level reached the env
    assert row["flags"] == generalise.flags(row, "msmar_minus_pursuit_only")
    a, b = row["per_seed"]["msmar"], row["per_seed"]["pursuit_only"]
    for m in generalise.TABLE_METRICS:
        diff = row["msmar_minus_pursuit_only"][m]
        assert diff["mean"] == pytest.approx(
            np.mean([x[m] - y[m] for x, y in zip(a, b, strict=True)])
        )
        for side in ("pursuit_only", "msmar"):
            v = row[side][m]
            assert 0.0 <= v["ci95"][0] <= v["mean"] <= v["ci95"][1] <= 1.0
        assert -1.0 <= diff["ci95"][0] <= diff["ci95"][1] <= 1.0
    rows = list(csv.DictReader((tmp_path / "gen" / "generalisation.csv").open()))
    cell = next(r for r in rows if r["metric"] == "crash_rate" and r["policy"] == "msmar")
    assert float(cell["mean"]) == pytest.approx(row["msmar"]["crash_rate"]["mean"])
    md = (tmp_path / "gen" / "generalisation.md").read_text()
    assert md in stdout and "| mixed level 0 / flee | success_rate |" in md
    for bad, needle in ((["--conditions", "mixed/fle"], "evader 'fle' must be one of"),
                        (["--conditions", "mixed/flee/7"], "level must be in [0, 3]"),
                        (["--conditions", "mixed/flee/n_obstacles=99"],
                         "n_obstacles=99 must be an integer in [0, 16]"),
                        (["--conditions", "mixed"], "must be SCENARIO/EVADER"),
                        (["--scenario", "mixed"], "leave out --scenario")):  # fmt: skip
        code, err = _cli(["evaluate", str(finished), "--generalisation", *bad])
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
