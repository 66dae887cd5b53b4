"""What a run writes while it trains: metrics.jsonl, metrics.csv and TensorBoard events
(`MetricsLog`), and the progress bar or log lines (`Progress`)."""

from __future__ import annotations

import csv
import io
import pathlib
import shutil
import sys

import tqdm

from msmar_jax.runs import run_io


class MetricsLog:
    """metrics.jsonl, metrics.csv (both rewritten atomically after every row) and
    TensorBoard events under tb/ (rebuilt from the rows on resume)."""

    def __init__(self, run_dir: pathlib.Path, rows: list[dict]):
        from tensorboardX import SummaryWriter

        self.run_dir, self.rows = run_dir, list(rows)
        shutil.rmtree(run_dir / "tb", ignore_errors=True)
        self.tb = SummaryWriter(str(run_dir / "tb"))
        for row in self.rows:
            self._scalars(row)
        self._write()

    def _scalars(self, row: dict) -> None:
        step = row.get("env_steps", 0)
        for k, v in row.items():
            if isinstance(v, float | int) and not isinstance(v, bool) and k not in ("task",):
                self.tb.add_scalar(f"{row['stage']}/{k}", v, step)

    def _write(self) -> None:
        run_io.write_text_atomic(
            self.run_dir / "metrics.jsonl",
            "".join(run_io.json.dumps(run_io.json_safe(r)) + "\n" for r in self.rows),
        )
        # per-run lists (a row's "per_run") stay in metrics.jsonl only
        fields = list(dict.fromkeys(k for r in self.rows for k, v in r.items()
                                    if not isinstance(v, dict | list)))  # fmt: skip
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(self.rows)
        run_io.write_text_atomic(self.run_dir / "metrics.csv", buf.getvalue())
        self.tb.flush()

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self._scalars(row)
        self._write()

    def close(self) -> None:
        self.tb.close()


class Progress:
    """One tqdm bar per stage on a terminal; one line per chunk otherwise (logs)."""

    def __init__(self, tasks: list, enabled: bool = True):
        self.totals = {}
        for t in tasks:
            self.totals[t.stage] = self.totals.get(t.stage, 0) + 1
        self.tty = enabled and sys.stderr.isatty()
        self.enabled = enabled
        self.bar, self.stage = None, None

    def update(self, task, done_in_stage: int, row: dict) -> None:
        if not self.enabled:
            return
        keys = (
            "level",
            "env_steps",
            "env_steps_per_s",
            "success",
            "crash",
            "switch",
            "danger",
            "disc_loss",
            "missed_danger",
        )
        info = {k: row[k] for k in keys if row.get(k) is not None}
        if not self.tty:
            text = " ".join(
                f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in info.items()
            )
            total = self.totals[task.stage]
            print(f"[{task.stage} {done_in_stage}/{total}] {text}", file=sys.stderr, flush=True)
            return
        if self.stage != task.stage:
            self.close()
            self.stage = task.stage
            self.bar = tqdm.tqdm(
                total=self.totals[task.stage],
                desc=task.stage,
                initial=done_in_stage - 1,
                file=sys.stderr,
                leave=True,
            )
        self.bar.set_postfix(
            {k: f"{v:.3g}" if isinstance(v, float) else v for k, v in info.items()}, refresh=False
        )
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
