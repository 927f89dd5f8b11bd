"""Configuration a user can trust: every key typed and bounded whatever the source, one line per refusal, and
config.toml that reads back as it was written."""

from __future__ import annotations

import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.training.config import FIELDS, key_rule, load_config, parse_overrides, saved_config
from tests.service import usfnav, usfnav_at_once

# bad values by the kind of rule they break, as a user types them
BAD_VALUES = {
    "finite": ["lr=inf", "lr=nan", "rmsprop_eps=-inf"],
    "integer": ["workers=2.7", "frames=1e6.5", "history=true", "t_max=five"],
    "range": ["gamma=1.5", "gamma=-1", "rmsprop_alpha=1", "dashboard_port=70000", "target_ratio=0.5"],
    "non-negative": ["entropy=-1", "value_coef=-0.1", "minutes=-3"],
    "positive": ["grad_clip=0", "status_seconds=0"],
    "choice": ["agent=dqn", "precision=fp16", "device=gpu", "dashboard_memory=lots"],
    "boolean": ["dashboard=yes", "vtrace=1"],
}


@pytest.mark.parametrize("kind", BAD_VALUES)
def test_each_rule_refuses_its_bad_values_in_one_line_naming_key_value_and_what_is_allowed(kind):
    for item in BAD_VALUES[kind]:
        key, _, text = item.partition("=")
        with pytest.raises(ValueError) as refused:
            load_config(None, parse_overrides([item]))
        message = str(refused.value)
        assert "\n" not in message and f"{key} = " in message and f"{key} must be" in message, message


def test_usfnav_train_refuses_each_bad_value_with_exit_code_2_before_anything_starts(tiny_dir, tmp_path):
    items = ["lr=inf", "lr=nan", "workers=2.7", "gamma=1.5", "gamma=-1", "entropy=-1", "grad_clip=0"]
    runs = {item: tmp_path / item.replace("=", "-") for item in items}
    command = ["train", "--agent", "zhu", "--scenes", str(tiny_dir), "--set"]
    results = usfnav_at_once({item: [*command, item, "--out", str(run)] for item, run in runs.items()}, expected=10)
    for item, result in results.items():
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1 and item.partition("=")[0] in lines[0], (item, result.stderr)
        assert not runs[item].exists(), f"{item}: the run began"


def test_the_same_rules_hold_in_a_config_file_and_in_a_saved_config(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("gamma = 1.5\nworkers = 2.7\n")
    with pytest.raises(ValueError, match=r"bad.toml.*gamma = 1.5 .*workers = 2.7") as refused:
        load_config(path)
    assert "\n" not in str(refused.value)
    with pytest.raises(ValueError, match="lr = inf"):
        saved_config({"lr": float("inf")})  # a checkpoint's config, or an actor's welcome
    assert load_config(None, parse_overrides(["frames=1e7"])).frames == 10_000_000  # a count may be spelled 1e7


def value(key: str) -> st.SearchStrategy:
    """Any value `key` allows, from its rule (so a new key is covered without touching this test)."""
    rule = key_rule(key)
    if rule.choices:
        values = st.sampled_from(rule.choices)
    elif rule.pattern:
        values = st.from_regex(rule.pattern, fullmatch=True)
    elif rule.kind is str:  # a path: quotes, backslashes, spaces, any unicode
        values = st.text(st.characters(exclude_categories=("Cs",)), max_size=30)
    elif rule.kind is bool:
        values = st.booleans()
    else:
        bounds = dict(rule.bounds)
        low = bounds.get(">=", bounds.get(">", -1e9))
        high = bounds.get("<=", bounds.get("<", 1e9))
        if rule.kind is int:
            values = st.integers(int(low), int(high))
        else:
            values = st.floats(low, high, exclude_min=">" in bounds, exclude_max="<" in bounds)
        if key == "target_ratio":
            values = st.one_of(st.just(0.0), st.floats(1.0, 100.0))
    values = st.one_of(values, st.sampled_from(rule.also)) if rule.also else values
    return st.one_of(st.none(), values) if rule.optional else values


CONFIGS = st.fixed_dictionaries({}, optional={key: value(key) for key in FIELDS})


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(CONFIGS)
def test_any_allowed_config_round_trips_through_config_toml_and_set(values):
    if values.get("goal_relabelling") or values.get("training_goals_per_scene"):  # held-out split only
        values = {**values, "goal_split": "heldout"}
    config = load_config(None, values)
    assert tomllib.loads(config.to_toml()) == {k: v for k, v in config.to_dict().items() if v is not None}
    assert saved_config(tomllib.loads(config.to_toml())) == config  # config.toml, as --resume reads it
    texts = [  # the same values typed on the command line
        f"{key}={str(v).lower() if isinstance(v, bool) else repr(v) if isinstance(v, float) else v}"
        for key, v in values.items()
        if v is not None and (not isinstance(v, str) or v == v.strip())
    ]
    typed = load_config(None, parse_overrides(texts))
    assert all(getattr(typed, t.partition("=")[0]) == getattr(config, t.partition("=")[0]) for t in texts)


def test_a_path_with_quotes_and_backslashes_survives_config_toml(tiny_dir, tmp_path):
    """A run folder whose config names such a path resumes: config.toml is written by a TOML writer."""
    run = tmp_path / "run"
    path = 'C:\\models\\"pre" trained\\phi.pt'
    first = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--frames", "200", "--out", str(run),
        "--set", "history=1", "--set", "envs_per_worker=4", "--set", f"pretrained={path}", expected=15,
    )  # fmt: skip
    assert first.returncode == 0, first.stderr
    assert load_config(run / "config.toml").pretrained == path
