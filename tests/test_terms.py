"""The term lists (kernels/terms.py): each term module sets its own switches, and a
constant that makes a term vanish turns off that term and what depends on it, nothing else."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from cortexwarp.kernels import terms as T
from cortexwarp.kernels.terms import ALL as TERMS, StepTerms

SWITCHES = StepTerms._fields[:-1]


def _model(**change):
    """The attributes the switches read, every term on unless ``change`` turns it off."""
    values = dict(elastic_stiffness=1.0, bending_stiffness=0.5, damping=0.1, growth_rate=0.01,
                  elastic_relaxation_time=100.0, bending_relaxation_time=200.0, pressure=0.01)
    values.update(change)
    return SimpleNamespace(
        **values,
        has_growth=values["growth_rate"] != 0.0,
        has_elastic_plasticity=math.isfinite(values["elastic_relaxation_time"]),
        has_bending_plasticity=math.isfinite(values["bending_relaxation_time"]),
    )


def test_each_switch_is_set_by_one_term_module():
    owners = {}
    for term in TERMS:
        for name in term.switches(_model()):
            owners.setdefault(name, []).append(term.__name__)
    assert sorted(owners) == sorted(SWITCHES)
    assert all(len(modules) == 1 for modules in owners.values()), owners
    assert all(tuple(term.switches(_model())) == term.SWITCHES for term in TERMS)


def test_the_world_bits_and_params_come_from_the_term_modules():
    from cortexwarp.kernels.worlds import WorldParams

    bits = [T.BIT[name] for name in SWITCHES] + [T.REST_LENGTH_CHANGES, T.BENDING_REST_LENGTH_CHANGES]
    assert len(set(bits)) == len(bits) and all(b & (b - 1) == 0 for b in bits)
    declared = [name for term in TERMS for name in term.PARAMS]
    assert declared == list(WorldParams.vars)[: len(declared)]
    for term in TERMS:
        assert set(term.params(_model(density=1.0), 0.1)) == set(term.PARAMS)


def test_each_integrator_has_every_term_and_a_list_without_one_misses_it():
    on = StepTerms.of(_model())
    assert on.missing(T.EXPLICIT) == () and on.missing(T.IMPLICIT) == ()
    without = tuple(term for term in T.IMPLICIT if term.__name__.rsplit(".", 1)[-1] != "pressure")
    assert on.missing(without) == ("pressure",)
    assert StepTerms.of(_model(pressure=0.0)).missing(without) == ()
    with pytest.raises(ValueError, match="has no pressure"):
        T.roles(without, "explicit_force", on)
    forces, bits = T.roles(T.EXPLICIT, "explicit_force", on)
    assert [f.key.rsplit(".", 1)[-1] for f in forces] == ["explicit_force"] * 3 and bits == (
        T.BIT["elastic"], T.BIT["bending"], T.BIT["pressure"])
    forces, bits = T.roles(T.EXPLICIT, "explicit_force", StepTerms.of(_model(bending_stiffness=0.0)))
    assert bits == (T.BIT["elastic"], T.BIT["pressure"])  # a term the step lacks is not compiled


@pytest.mark.parametrize(
    "change, off",
    [
        ({}, set()),
        ({"elastic_stiffness": 0.0}, {"elastic", "elastic_plasticity"}),
        ({"bending_stiffness": 0.0}, {"bending", "bending_plasticity"}),
        ({"damping": 0.0}, {"damping"}),
        ({"growth_rate": 0.0}, {"growth"}),
        ({"pressure": 0.0}, {"pressure"}),
        ({"elastic_relaxation_time": math.inf}, {"elastic_plasticity"}),
        ({"bending_relaxation_time": math.inf}, {"bending_plasticity"}),
    ],
)
def test_a_vanishing_constant_turns_off_its_term(change, off):
    terms = StepTerms.of(_model(**change))
    assert {name for name in SWITCHES if not getattr(terms, name)} == off
    assert terms.mixed == 0
