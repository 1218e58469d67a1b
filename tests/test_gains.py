"""Gains pytrees: defaults, validation naming the field, gains-file round trip and bad files."""

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control.gains import (
    GAINS_VERSION,
    AdmittanceGains,
    PaperGains,
    default_gains,
    default_paper_gains,
    load_gains,
    save_gains,
    validate_gains,
)
from gen3jax.model import gen3


@pytest.fixture(scope="module")
def model():
    return gen3()


def test_defaults_are_valid_pytrees_in_model_dtype(model):
    for g in (default_gains(model), default_paper_gains(model)):
        validate_gains(g)
        leaves = jax.tree_util.tree_leaves(g)
        assert len(leaves) == len(g._fields)
        assert all(leaf.dtype == model.dtype for leaf in leaves)
    g32 = default_gains(gen3(dtype=jnp.float32))
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(g32))


@pytest.mark.parametrize(
    "field, index, value, message",
    [
        ("damping", 3, np.nan, "damping[3] is not finite"),
        ("cutoff_hz", 0, np.inf, "cutoff_hz[0] is not finite"),
        ("damping", 2, -1.0, "damping[2] must be > 0"),
        ("inertia", 6, 0.0, "inertia[6] must be > 0"),
        ("stiffness", 1, -0.5, "stiffness[1] must be >= 0"),
        ("speed_fraction", 4, 1.5, "speed_fraction[4] must be in (0, 1]"),
        ("repulsion_zone", 2, 0.0, "repulsion_zone[2] must be > 0"),
        ("deadband_width", 5, -0.1, "deadband_width[5] must be > 0"),
    ],
)
def test_validation_names_field_and_joint(model, field, index, value, message):
    g = default_gains(model)
    bad = g._replace(**{field: getattr(g, field).at[index].set(value)})
    with pytest.raises(ValueError, match=re.escape(message)):
        validate_gains(bad)


def test_validation_shapes_and_paper_fields(model):
    g = default_gains(model)
    with pytest.raises(ValueError, match=r"damping must have shape \(7,\)"):
        validate_gains(g._replace(damping=g.damping[:6]))
    p = default_paper_gains(model)
    with pytest.raises(ValueError, match="k must be > 0"):
        validate_gains(p._replace(k=jnp.asarray(-1.0)))
    with pytest.raises(ValueError, match="k is not finite"):
        validate_gains(p._replace(k=jnp.asarray(np.nan)))
    with pytest.raises(TypeError):
        validate_gains({"k": 1.0})


def test_validation_skips_traced_values(model):
    # Inside jit the values are unknown: validation must not raise (nor be a trace-time error).
    g = default_gains(model)
    jax.jit(lambda gg: (validate_gains(gg), gg.damping)[1])(g)


@pytest.mark.parametrize("make", [default_gains, default_paper_gains])
def test_file_round_trip(tmp_path, model, make):
    g = make(model)
    g = jax.tree_util.tree_map(lambda x: x * 1.2345678901234567, g)  # not round numbers
    path = tmp_path / "gains.json"
    meta = {"loss": 0.125, "config": {"dt": 0.001}, "note": "tuned"}
    save_gains(path, g, meta)
    loaded, meta2 = load_gains(path)
    assert type(loaded) is type(g) and meta2 == meta
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # JSON keeps float64 exactly
    doc = json.loads(path.read_text())
    assert doc["version"] == GAINS_VERSION and doc["format"] == "gen3jax.gains"
    loaded32, _ = load_gains(path, dtype=jnp.float32)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(loaded32))


def _write(tmp_path, doc, raw=None):
    path = tmp_path / "g.json"
    path.write_text(raw if raw is not None else json.dumps(doc))
    return path


def test_bad_files(tmp_path, model):
    good_path = tmp_path / "good.json"
    save_gains(good_path, default_gains(model), {})
    good = json.loads(good_path.read_text())

    def edited(**changes):
        doc = json.loads(json.dumps(good))
        doc.update(changes)
        return doc

    cases = [
        (None, "{not json", "not JSON"),
        (edited(format="other"), None, "not a gains file"),
        (edited(version=GAINS_VERSION + 1), None, "unsupported version"),
        (edited(kind="pid"), None, "unknown kind"),
        (edited(gains={k: v for k, v in good["gains"].items() if k != "damping"}), None, r"missing.*\['damping'\]"),
        (edited(gains={**good["gains"], "gain_x": 1.0}), None, r"unknown field\(s\) \['gain_x'\]"),
        (edited(gains={**good["gains"], "damping": [1.0] * 6}), None, r"damping must have shape \(7,\)"),
        (edited(gains={**good["gains"], "damping": ["a"] * 7}), None, "numbers"),
        (edited(gains={**good["gains"], "damping": [-1.0] * 7}), None, r"damping\[0\] must be > 0"),
    ]
    for doc, raw, message in cases:
        with pytest.raises(ValueError, match=message):
            load_gains(_write(tmp_path, doc, raw))
    nan_doc = edited(gains={**good["gains"], "damping": [float("nan")] + good["gains"]["damping"][1:]})
    with pytest.raises(ValueError, match=r"damping\[0\] is not finite"):
        load_gains(_write(tmp_path, None, json.dumps(nan_doc)))  # json writes NaN; load must reject it
    with pytest.raises(FileNotFoundError):
        load_gains(tmp_path / "missing.json")


def test_save_refuses_invalid_gains_and_meta(tmp_path, model):
    g = default_gains(model)
    with pytest.raises(ValueError, match="damping"):
        save_gains(tmp_path / "x.json", g._replace(damping=-g.damping))
    with pytest.raises(ValueError, match="meta"):
        save_gains(tmp_path / "x.json", g, {"bad": object()})
    assert not (tmp_path / "x.json").exists()
    assert isinstance(default_paper_gains(model), PaperGains) and isinstance(g, AdmittanceGains)
