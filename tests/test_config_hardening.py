"""Config hardening (issue 14): every count has an upper bound, every float is finite,
every profile of a file is validated, and no file or --set value (deep nesting, a wrong
encoding, random bytes, huge integers) gives anything but a one-line ConfigError naming
the file or --set. A property test over values built from the config schema, and a few
`msmar train` subprocesses (exit 2, one line, no traceback)."""

from __future__ import annotations

import dataclasses
import datetime
import math
import pathlib
import subprocess
import sys
import tempfile
import tomllib
import typing

import pytest
import tomli_w
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import envs
from msmar_jax import cli, methods
from msmar_jax.core import networks as encoders
from msmar_jax.methods.msmar import config as pipeline
from msmar_jax.methods.msmar import discriminator, recovery
from msmar_jax.methods.msmar.config import MsmarConfig
from msmar_jax.runs import config, plan

REPO = pathlib.Path(__file__).resolve().parents[1]
TOML = REPO / "experiments/configs/msmar.toml"
HUGE = 2**62


def _schema(cls=MsmarConfig, prefix=""):
    """(dotted key, field type) of every leaf field of the config, nested tables walked."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            yield from _schema(tp, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", tp


SCHEMA = dict(_schema())
INT_KEYS = [k for k, tp in SCHEMA.items() if tp is int or tp == tuple[int, ...]]
FLOAT_KEYS = [k for k, tp in SCHEMA.items() if tp is float]
LR_KEYS = [k for k in FLOAT_KEYS if k.endswith("lr")]
WORDS = sorted(
    {*envs.EVADERS, *envs.SCENARIOS, *encoders.ENCODER_KINDS, *discriminator.LOSSES,
     *discriminator.TARGETS, *recovery.COSTS, "msmar", *pipeline.PURSUIT_DEMOS,
     *pipeline.RECOVERY_DEMOS, config.NONE}
)  # fmt: skip


def _set(key: str, value) -> str:
    """`key=VALUE` with VALUE written as TOML."""
    return f"{key}={tomli_w.dumps({'v': value})[4:].strip()}"


def _refused(source: str, *, sets=(), data=None, profile=None) -> str:
    """The ConfigError message of resolving `data` (default {}) with `sets`."""
    with pytest.raises(config.ConfigError) as info:
        config.resolve({} if data is None else data, source, profile, sets)
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 1000, msg
    return msg


def _load_refused(path: pathlib.Path, sets=(), profile=None) -> str:
    with pytest.raises(config.ConfigError) as info:
        config.load(path, profile, sets)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg and len(msg) < 1000, msg
    return msg


# ------------------------------------------------------------- bounds and finiteness


def test_defaults_and_the_toml_profiles_are_within_the_bounds():
    assert config.load(TOML) == MsmarConfig() == config.load(TOML, "full")
    for name in config.profiles(TOML):
        plan.plan(methods.get("msmar"), config.load(TOML, name))


@pytest.mark.parametrize("key", INT_KEYS)
def test_every_count_has_an_upper_bound(key):
    value = HUGE if SCHEMA[key] is int else [HUGE]
    msg = _refused("c.toml", sets=[_set(key, value)])
    assert f"{key}=" in msg and "must be <= " in msg and f"{HUGE}" in msg, msg


@pytest.mark.parametrize("key", [k for k, tp in SCHEMA.items() if tp == tuple[int, ...]])
def test_every_int_list_has_a_length_bound(key):
    msg = _refused("c.toml", sets=[_set(key, [0 if key == "levels" else 1] * 1000)])
    assert f"{key}=" in msg and "must have at most" in msg, msg


def test_a_long_list_of_evaders_is_refused():
    msg = _refused("c.toml", sets=[_set("eval_pursuit_evaders", ["flee"] * 1000)])
    assert "eval_pursuit_evaders must have at most" in msg


@pytest.mark.parametrize("bad", ["inf", "-inf", "nan"])
@pytest.mark.parametrize("key", FLOAT_KEYS)
def test_every_float_must_be_finite(key, bad):
    msg = _refused("c.toml", sets=[f"{key}={bad}"])
    assert f"{key}=" in msg and "must be a finite number" in msg, msg


@pytest.mark.parametrize("value", [1e308, 2.0, pytest.param(10**400, id="10**400")])
@pytest.mark.parametrize("key", LR_KEYS)
def test_learning_rates_are_at_most_one(key, value):
    msg = _refused("c.toml", sets=[f"{key}={value}"])
    assert f"{key}=" in msg and ("must be in (0.0, 1.0]" in msg or "finite" in msg), msg


def test_max_grad_norm_is_bounded():
    for key in ("pursuit.max_grad_norm", "recovery.ddpg.max_grad_norm"):
        assert "must be in (0.0, 1000000.0]" in _refused("c.toml", sets=[f"{key}=1e300"])


# ----------------------------------------------------------------------- profiles


def test_profiles_must_be_a_table_of_tables(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("profiles = 3\n")
    assert "profiles=3 must be a table of tables" in _load_refused(path)
    with pytest.raises(config.ConfigError):
        config.profiles(path)
    path.write_text("[profiles]\nquick = 3\n")
    assert "profiles.quick=3 must be a table" in _load_refused(path, profile="quick")


@pytest.mark.parametrize(
    "body, needle",
    [
        ("sedes = 2", "unknown key 'sedes'; did you mean 'seeds'?"),
        ("seeds = -2", "seeds=-2 must be >= 1"),
        ("pursuit_hyper = { actor_lr = inf }", "pursuit_hyper.actor_lr=inf must be a finite"),
        ("disc = 3", "disc=3 must be a table [disc]"),
    ],
)
def test_an_unselected_profile_is_validated_too(tmp_path, body, needle):
    path = tmp_path / "p.toml"
    path.write_text(f"seeds = 2\n[profiles.quick]\nseeds = 1\n[profiles.broken]\n{body}\n")
    for profile in (None, "quick"):
        msg = _load_refused(path, profile=profile)
        assert "[profiles.broken]" in msg and needle in msg, msg


# -------------------------------------------------------------- files and --set text


def test_deep_nesting_is_one_line(tmp_path):
    path = tmp_path / "deep.toml"
    for depth in (20, 300, 5000):
        path.write_text("levels = " + "[" * depth + "]" * depth + "\n")
        assert "deeper than" in _load_refused(path)
        msg = _refused("c.toml", sets=["levels=" + "[" * depth + "]" * depth])
        assert msg.startswith("--set 'levels=[[[") and "deeper than" in msg
    path.write_text("a" + ".a" * 5000 + " = 1\n")  # dotted keys: deep tables
    assert "deeper than" in _load_refused(path)
    path.write_text("v = " + "{a = " * 2000 + "1" + "}" * 2000 + "\n")
    assert "deeper than" in _load_refused(path)
    deep = {}
    for _ in range(5000):
        deep = {"pursuit": deep}
    assert "deeper than" in _refused("dict", data=deep)


@pytest.mark.parametrize(
    "content, needle",
    [
        ("seeds = 2\n".encode("utf-16"), "not UTF-8 text"),
        ("# café\nseeds = 2\n".encode("latin-1"), "not UTF-8 text"),
        (bytes(range(256)) * 4, "not"),
        (b"seeds = 1" + b"0" * 100_000 + b"\n", "not valid TOML"),
        (b"seeds = 2\x00\n", "not valid TOML"),
    ],
)
def test_undecodable_files_name_the_file(tmp_path, content, needle):
    path = tmp_path / "enc.toml"
    path.write_bytes(content)
    assert needle in _load_refused(path)


def test_a_huge_integer_in_set_is_one_line():
    msg = _refused("c.toml", sets=["seeds=1" + "0" * 100_000])
    assert msg.startswith("--set 'seeds=100") and "not a valid value" in msg


def test_a_directory_is_not_a_config(tmp_path):
    assert "cannot read" in _load_refused(tmp_path)


# ----------------------------------------------------------------- property test


def _weighted(*options):
    """One of the strategies (weight, strategy), drawn in proportion to the weights."""
    table = [s for w, s in options for _ in range(w)]
    return st.integers(0, len(table) - 1).flatmap(lambda i: table[i])


def _valid_int(key):
    """Mostly a small valid count, else an edge of a bound or anything."""
    return _weighted(
        (6, st.integers(0, 4) if key == "levels" else st.integers(1, 16)),
        (1, st.sampled_from([0, -1, 8192, 8193, 65_536, 100_001, 2**30, 2**31, 2**63])),
        (1, st.integers(-(2**70), 2**70)),
    )


def _value(key, tp):
    """A value for field `key` of type `tp`: mostly of its type, sometimes anything."""
    if tp is int:
        right = _valid_int(key)
    elif tp == tuple[int, ...]:
        right = st.lists(_valid_int(key), max_size=20)
    elif tp is float:
        right = _weighted(
            (4, st.floats(0.001, 0.9)),
            (1, st.floats(-2, 2)),
            (1, st.floats(allow_nan=True, allow_infinity=True)),
        )
    elif tp == tuple[str, ...]:
        right = st.lists(st.sampled_from(WORDS), max_size=6)
    else:  # str or str | None
        right = st.one_of(st.sampled_from(WORDS), st.text(max_size=30))
    return _weighted((6, right), (1, _ANY))


_LEAF = st.one_of(
    st.integers(-(2**80), 2**80),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.booleans(),
    st.datetimes(max_value=datetime.datetime(9999, 1, 1)),
    st.dates(),
)
_ANY = st.recursive(
    _LEAF,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=12,
)
_KNOWN = st.sampled_from(sorted(SCHEMA))
_KEY = _weighted(
    (12, _KNOWN),
    (1, _KNOWN.map(lambda k: k[:-1] + "x")),  # a near-miss
    (1, st.from_regex(r"[a-z_]{1,10}(\.[a-z_]{1,10}){0,2}", fullmatch=True)),
)


@st.composite
def _entries(draw, max_size=5):
    """{dotted key: value} from the schema, with unknown keys and wrong values."""
    out = {}
    for key in draw(st.lists(_KEY, max_size=max_size)):
        out[key] = draw(_value(key, SCHEMA[key]) if key in SCHEMA else _ANY)
    return out


def _nest(entries: dict) -> dict:
    tree: dict = {}
    for key, value in entries.items():
        node = tree
        *parents, last = key.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
        node[last] = value
    return tree


def _toml(tree: dict) -> str | None:
    try:
        return tomli_w.dumps(tree)
    except (TypeError, ValueError):  # a value TOML cannot hold
        return None


def _check(load, *where: str):
    """`load()` gives a config that plans and has only in-range numbers, or raises a
    one-line ConfigError naming one of `where` (the file, "--set"); nothing else."""
    try:
        cfg = load()
    except config.ConfigError as exc:
        msg = str(exc)
        assert "\n" not in msg and "\r" not in msg, msg
        assert any(w in msg for w in where), msg
        event("refused")
        return
    event("loaded")
    assert isinstance(cfg, MsmarConfig)
    assert plan.plan(methods.get(cfg.method), cfg)
    for key in SCHEMA:
        value = cfg
        for part in key.split("."):
            value = getattr(value, part)
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, int):
                assert abs(v) < 2**31, (key, v)
            elif isinstance(v, float):
                assert math.isfinite(v), (key, v)
    assert config.resolve(tomllib.loads(config.dumps(cfg)), "round trip") == cfg


_PROPERTY = settings(
    max_examples=200,
    deadline=5000,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


@pytest.fixture(scope="module")
def folder():
    with tempfile.TemporaryDirectory() as d:
        yield pathlib.Path(d)


@_PROPERTY
@given(
    base=_entries(),
    profiles=st.dictionaries(st.sampled_from(["quick", "full", "x y"]), _entries(3), max_size=2),
    bad_profiles=st.sampled_from([None, None, None, 3, [1], {"p": 3}, {"p": [{}]}]),
    pick=st.sampled_from([None, "quick", "full", "nope"]),
    sets=st.lists(st.tuples(_KEY, st.booleans()), max_size=3),
    data=st.data(),
)
def test_property_toml_files_and_sets(folder, base, profiles, bad_profiles, pick, sets, data):
    tree = _nest(base)
    tree.pop(config.PROFILES_KEY, None)
    if profiles:
        tree[config.PROFILES_KEY] = {k: _nest(v) for k, v in profiles.items()}
    if bad_profiles is not None:
        tree[config.PROFILES_KEY] = bad_profiles
    text = _toml(tree)
    if text is None:
        return
    path = folder / "prop.toml"
    path.write_text(text, encoding="utf-8")
    args = []
    for key, raw in sets:
        if raw:
            args.append(f"{key}={data.draw(st.text(max_size=30))}")
        else:
            value = data.draw(_value(key, SCHEMA[key]) if key in SCHEMA else _ANY)
            setting = _toml({"v": value})
            if setting is not None:
                args.append(f"{key}={setting[4:].strip()}")
    _check(lambda: config.load(path, pick, args), str(path), *(["--set "] if args else []))


@_PROPERTY
@given(
    content=st.one_of(
        st.binary(max_size=300),
        st.text(max_size=200).map(str.encode),
        st.text(max_size=100).map(lambda t: t.encode("utf-16")),
        st.builds(
            lambda e, i, c: ((_toml(_nest(e)) or "")[:i] + c + (_toml(_nest(e)) or "")[i:]),
            _entries(), st.integers(0, 200), st.text(max_size=3),
        ).map(str.encode),
        st.integers(1, 3000).map(lambda d: ("v = " + "[" * d + "]" * d).encode()),
    ),
    pick=st.sampled_from([None, "quick"]),
)  # fmt: skip
def test_property_any_bytes_as_a_file(folder, content, pick):
    path = folder / "bytes.toml"
    path.write_bytes(content)
    _check(lambda: config.load(path, pick), str(path))


@_PROPERTY
@given(
    text=st.one_of(
        st.text(max_size=60),
        st.tuples(_KEY, st.text(max_size=40)).map("=".join),
        st.tuples(_KEY, st.integers(1, 3000)).map(lambda k: f"{k[0]}={'[' * k[1]}{']' * k[1]}"),
        st.tuples(_KEY, st.integers(4000, 6000)).map(lambda k: f"{k[0]}=1{'0' * k[1]}"),
    )
)
def test_property_any_set_text(text):
    _check(lambda: config.resolve({}, "c.toml", None, [text]), "--set ", "c.toml")


# ------------------------------------------------------------------- subprocesses


def _train(tmp_path, content: bytes, *args) -> subprocess.CompletedProcess:
    path = tmp_path / "c.toml"
    path.write_bytes(content)
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "msmar_jax", "train", str(path), "--out", str(out), *args],
        cwd=REPO, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()
    return proc


@pytest.mark.parametrize(
    "content, args, needle",
    [
        (b"seeds = 2\n", ["--set", f"pursuit_chunks={HUGE}"], "must be <= 100000"),
        (b"[pursuit]\nbuffer_capacity = 4611686018427387904\n", [], "must be <= 1073741824"),
        (b"levels = " + b"[" * 5000 + b"]" * 5000 + b"\n", [], "deeper than"),
        ("seeds = 2\n".encode("utf-16"), [], "not UTF-8 text"),
        (b"[profiles.other]\npursuit_hyper = { critic_lr = inf }\n", [], "[profiles.other]"),
    ],
)
def test_msmar_train_refuses_with_exit_2(tmp_path, capsys, content, args, needle):
    # in this process (cli.main, as `msmar` calls it); one of the cases also as a real
    # `msmar train` process below
    path = tmp_path / "c.toml"
    path.write_bytes(content)
    out = tmp_path / "run"
    capsys.readouterr()
    assert cli.main(["train", str(path), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert needle in err and str(path) in err and not out.exists(), err


def test_msmar_train_process_refuses_with_exit_2_and_one_line(tmp_path):
    proc = _train(tmp_path, b"levels = " + b"[" * 5000 + b"]" * 5000 + b"\n")
    assert "deeper than" in proc.stderr and str(tmp_path / "c.toml") in proc.stderr, proc.stderr


@pytest.mark.parametrize(
    "slots, levels, needle",
    [
        (6, [0, 1], "for train_scenario='mixed' (n_obstacles=8 must be an integer in [0, 6]"),
        (10, [0, 3], "for levels=[0, 3] (up to 16 obstacles)"),
    ],
)
def test_too_few_obstacle_slots_are_refused_when_the_config_is_read(slots, levels, needle):
    """A scenario or curriculum level with more obstacles than the observation's slots
    is a config error naming the key, not a failure inside the env later (or a level's
    obstacles silently beyond the slots)."""
    sets = [f"recovery.ddpg.max_obstacles={slots}", f"disc.max_obstacles={slots}",
            f"levels={levels}"]  # fmt: skip
    with pytest.raises(config.ConfigError, match="recovery.ddpg.max_obstacles=") as err:
        config.load(TOML, None, sets)
    assert needle in str(err.value) and "\n" not in str(err.value)
    config.load(TOML, None, [s.replace(f"={slots}", "=16") for s in sets])  # enough: fine


def test_shared_stages_are_bounded_by_the_donor_methods_stages():
    """--from a pursuit_only run (one stage) gives an MSMAR run its stage 1 only, even
    where the configs agree on the discriminator's keys too; an MSMAR donor gives stages
    1-2; a differing stage-1 key gives nothing; never the receiver's last stage."""
    from msmar_jax import methods
    from msmar_jax.runs import plan

    msmar, only = methods.get("msmar"), methods.get("pursuit_only")
    assert [s.name for s in only.stages] == ["pursuit"]
    assert plan.shared_stages(msmar, [], only) == 1
    assert plan.shared_stages(msmar, [], msmar) == 2
    assert plan.shared_stages(msmar, [], methods.get("msmar_spec")) == 2
    assert plan.shared_stages(msmar, ["disc.lr"], msmar) == 1
    assert plan.shared_stages(msmar, ["pursuit_bc_weight"], msmar) == 0
    assert plan.shared_stages(only, [], msmar) == 0


def test_slot_context_and_slot_fraction_identities_and_bad_values():
    """disc.slot_context = "ego": stage 1 shared, stages 2-3 new trainings; at its neutral
    value ("none") the key is left out of stored identities; a bad value or "ego" over
    the flat observation is one line naming the key."""
    from msmar_jax import methods
    from msmar_jax.runs import sweep_store

    msmar = methods.get("msmar")
    ids = {v: [sweep_store.identity(msmar, config.load(TOML, "quick", [f"disc.slot_context={v}"]),
                                    0, i) for i in range(3)]
           for v in ("none", "ego")}  # fmt: skip
    default = [sweep_store.identity(msmar, config.load(TOML, "quick"), 0, i) for i in range(3)]
    assert ids["none"] == default
    assert ids["ego"][0] == default[0] and ids["ego"][1] != default[1]
    assert ids["ego"][2] != default[2]
    for sets, needle in [(["disc.slot_context=slots"], "slot_context='slots' must be one of"),
                         (["disc.encoder=none", "disc.slot_context=ego"],
                          "slot_context must be 'none' without an obstacle encoder")]:  # fmt: skip
        with pytest.raises(config.ConfigError, match=needle) as err:
            config.load(TOML, "quick", sets)
        assert "\n" not in str(err.value)
    # slot_fraction (the attention slot MLP on the valid slots only; 0.4 the default): any
    # other value is a new training from the stage that reads it on (0, every slot, is
    # left out of identities: the stored trainings before the key, test_baselines)
    for key, first_new in [("disc.slot_fraction", 1), ("recovery.ddpg.slot_fraction", 2)]:
        for value, new in [(0.4, 3), (0.0, first_new), (0.25, first_new)]:
            cfg = config.load(TOML, "quick", [f"{key}={value}"])
            got = [sweep_store.identity(msmar, cfg, 0, i) for i in range(3)]
            same = [a == b for a, b in zip(got, default, strict=True)]
            assert same == [i < new for i in range(3)]
        with pytest.raises(config.ConfigError, match="slot_fraction=1.5") as err:
            config.load(TOML, "quick", [f"{key}=1.5"])
        assert "\n" not in str(err.value)
