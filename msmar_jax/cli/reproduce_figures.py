"""The figures of `msmar reproduce` from a finished `runs.reproduce.Reproduction`:

- fig2_<scenario>.png: one held-out test episode (the same key) of pursuit only and
  MSMAR side by side, seed 0, in spheres_paper and cylinders (paper Figure 2). The
  episode: among MSMAR's captures with no danger step, the one where its recovery policy
  acted most (`render.pick_episode`), so the picture shows an escape that worked.
- fig3_training.png: the three stages' curves over seeds (paper Figure 3): pursuit
  reward and capture rate per chunk, the discriminator's fitting loss, and the
  recovery stage's env reward of the combined agent and danger-step fraction.
- fig4_ablation.png: the recovery-stage curves of the ablations (paper Figure 4).
- fig5_baselines.png: the trained baselines' own curves (no figure in the paper): per
  chunk of each method's last stage (after the shared stage 1), the capture, crash and
  danger-step rates of negative reward and primal-dual beside MSMAR's combined agent,
  and primal-dual's multiplier lambda, so a reader can see each baseline learned.

Learning speed (the paper's "attention learns faster"): per seed, the area under the
recovery-stage danger-step-fraction curve over the learning chunks (lower is safer
sooner; `reproduce_plots.area_under_curve`, the curve's mean level), each ablation paired
with MSMAR by seed (`reproduce_report.paired_ci`).
"""

from __future__ import annotations

import functools

import numpy as np

from msmar_jax.cli import reproduce_plots as rp

FIG4_METRICS = (("danger", "danger-step fraction"), ("success", "capture rate"))


def _series(rep, name: str, stage: str, metric: str):
    p = rep.by_name[name]
    got = rep.curves(rep.sweep, p, stage, metric)
    if got is None:
        return None
    x, runs = got
    return {"x": x, "runs": runs}


RATE_CURVES = ("success", "crash", "danger")  # rates in [0, 1]: bands cut there


def training_figure(rep):
    """Figure 3 of MSMAR's runs: a panel per stage curve whose unit records are in
    rep.out/units (a stage whose training came from elsewhere into the store has none);
    None when there is none at all."""

    def panel(title, ylabel, stage, metric):
        s = _series(rep, "msmar", stage, metric)
        out = {"title": title, "xlabel": "env steps per run", "ylabel": ylabel,
               "series": {"MSMAR": s}}  # fmt: skip
        return {**out, "bounds": (0.0, 1.0)} if metric in RATE_CURVES else out

    disc = rep.disc_curves(rep.sweep, rep.by_name["msmar"])
    panels = [
        panel("(a) stage 1: pursuit reward", "env reward per step", "pursuit", "reward"),
        panel("(a') stage 1: capture rate", "captures / finished episodes", "pursuit",
              "success"),  # fmt: skip
        {"title": "(b) stage 2: discriminator loss", "xlabel": "fitting step (Adam)",
         "ylabel": f"{rep.base.disc.loss} loss", "series": {"MSMAR": None if disc is None
                                                             else {"x": disc[0], "runs": disc[1]}}},
        panel("(c) stage 3: combined agent's reward", "env reward per step", "recovery",
              "reward"),  # fmt: skip
        panel("(d) stage 3: danger", "danger-step fraction", "recovery", "danger"),
    ]  # fmt: skip
    panels = [p for p in panels if p["series"]["MSMAR"] is not None]
    return rp.curves_figure(panels, "MSMAR training (paper Figure 3)") if panels else None


def ablation_figure(rep):
    """Figure 4: the recovery-stage curves of the ablations."""
    from msmar_jax.runs import reproduce

    names = [n for n in reproduce.curves(rep.entries) if n in rep.by_name]
    panels = []
    for metric, ylabel in FIG4_METRICS:
        series = {}
        for n in names:
            s = _series(rep, n, "recovery", metric)
            if s is not None:
                series[rep.entries[n].label] = s
        panels.append({"title": f"stage 3: {ylabel}", "xlabel": "env steps per run",
                       "ylabel": ylabel, "series": series,
                       **({"bounds": (0.0, 1.0)} if metric in RATE_CURVES else {})})  # fmt: skip
    return rp.curves_figure(panels, "Recovery-stage learning of the ablations (paper Figure 4)")


BASELINE_METRICS = (
    ("success", "capture rate"),
    ("crash", "crash rate"),
    ("danger", "danger-step fraction"),
)


def baselines_figure(rep):
    """The trained baselines' last-stage curves beside MSMAR's stage 3 (Table 2's rows
    that train after stage 1), with primal-dual's lambda."""
    names = [n for n in ("msmar", "negative_reward", "primal_dual") if n in rep.by_name]

    def last_stage(n):
        return rep.sweep.methods[rep.by_name[n].index].stages[-1].name

    panels = []
    for metric, ylabel in BASELINE_METRICS:
        series = {}
        for n in names:
            s = _series(rep, n, last_stage(n), metric)
            if s is not None:
                series[rep.entries[n].label] = s
        if len(series) > ("msmar" in names):  # a baseline's curve, not MSMAR's alone
            panels.append({"title": ylabel, "xlabel": "env steps per run (after stage 1)",
                           "ylabel": ylabel, "series": series, "bounds": (0.0, 1.0)})  # fmt: skip
    if "primal_dual" in names:
        s = _series(rep, "primal_dual", last_stage("primal_dual"), "lambda")
        if s is not None:
            panels.append({"title": "primal-dual: lambda", "xlabel": "env steps per run",
                           "ylabel": "Lagrange multiplier",
                           "series": {rep.entries["primal_dual"].label: s}})  # fmt: skip
    return rp.curves_figure(panels, "Trained baselines against MSMAR's stage 3") if (
        panels) else None  # fmt: skip


def learning_speed(rep) -> dict:
    """Per ablation: the mean danger-step fraction over stage 3's learning chunks (area
    under the curve / its span) per seed, and the paired difference to MSMAR."""
    from msmar_jax.runs import reproduce, reproduce_report

    out, ref = {}, None
    for n in reproduce.curves(rep.entries):
        if n not in rep.by_name:
            continue
        s = _series(rep, n, "recovery", "danger")
        if s is None:
            continue
        auc = rp.area_under_curve(s["x"], s["runs"])
        out[n] = {"label": rep.entries[n].label, "auc_danger": [float(a) for a in auc],
                  "mean": float(np.mean(auc))}  # fmt: skip
        if n == "msmar":
            ref = auc
    if ref is not None and len(ref) >= 2:
        for n, v in out.items():
            if n != "msmar":
                v["minus_msmar"] = reproduce_report.paired_ci(v["auc_danger"], list(ref))
    return {"measure": "mean danger-step fraction over the stage-3 chunks (area under the "
                       "curve / env steps); lower is safer sooner", "entries": out}  # fmt: skip


def _trace(evaluate, plotting, env, act, key, risk_of=None):
    def act_risk(obs, g):
        action, rec = act(obs, g)
        risk = risk_of(obs, g) if risk_of is not None else g * 0.0
        return action, rec, risk

    t = evaluate.trace_episode(env, env.params, act_risk, key, int(env.params.max_steps))
    return plotting.EpisodeTrace(
        pursuer=t["pursuer"], evader=t["evader"], range_m=t["range"], g=t["g"],
        dt=float(env.params.dt), obstacles=plotting.ObstacleSet.from_env(t["obstacles"]),
        recovery=t["recovery"],
    )  # fmt: skip


def trajectory_figures(rep) -> list:
    """Figure 2 in each scenario of FIG2_SCENARIOS: [(scenario, figure, episode)]."""
    import jax

    from msmar_jax import methods
    from msmar_jax.cli import plotting, render
    from msmar_jax.runs import evaluate

    out = []
    agents = {}
    for name in ("pursuit_only", "msmar"):
        p = rep.by_name[name]
        method = methods.get(p.cfg.method)
        policy = method.policies[method.main]
        params = rep.params(rep.sweep, p, 0)
        act = functools.partial(policy.act, p.cfg, params, method.hyper(p.cfg))
        score = None
        if policy.score is not None:
            score = functools.partial(policy.score, p.cfg, params)
        agents[name] = (p.cfg, act, score)
    cfg = agents["msmar"][0]
    keys = evaluate.eval_keys(cfg.eval_episodes, "test")
    from msmar_jax.runs import reproduce

    for scenario in reproduce.FIG2_SCENARIOS:
        env = cfg.eval_env(scenario)
        act = agents["msmar"][1]
        run_all = jax.jit(lambda k, env=env, act=act: evaluate.run_episodes(
            env, env.params, act, k, int(env.params.max_steps)))  # fmt: skip
        episode = render.pick_episode(jax.device_get(run_all(keys)))
        traces = {}
        for name, label in (("pursuit_only", "pursuit only"), ("msmar", "MSMAR")):
            c, a, score = agents[name]
            traces[label] = _trace(evaluate, plotting, c.eval_env(scenario), a, keys[episode],
                                   score)  # fmt: skip
        title = (f"{scenario}, test episode {episode} (seed 0), {cfg.eval_evader} evader: "
                 "pursuit only vs MSMAR (orange: recovery policy acting)")  # fmt: skip
        out.append((scenario, rp.trajectory_figure(traces, title, **plotting.env_limits(
            env.params)), episode))  # fmt: skip
    return out


def write_all(rep) -> dict:
    """Every figure into rep.out; returns {"files": [paths], "learning_speed": {...},
    "fig2_episodes": {scenario: episode}}."""
    training = training_figure(rep)
    files = [] if training is None else [rp.save(training, rep.out / "fig3_training.png")]
    files.append(rp.save(ablation_figure(rep), rep.out / "fig4_ablation.png"))
    baselines = baselines_figure(rep)
    if baselines is not None:
        files.append(rp.save(baselines, rep.out / "fig5_baselines.png"))
    episodes = {}
    for scenario, fig, episode in trajectory_figures(rep):
        files.append(rp.save(fig, rep.out / f"fig2_{scenario}.png"))
        episodes[scenario] = episode
    return {"files": files, "learning_speed": learning_speed(rep), "fig2_episodes": episodes}
