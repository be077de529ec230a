"""The term list (kernels/explicit.py, TERMS): each term module sets its own switches, and a
constant that makes a term vanish turns off that term and what depends on it, nothing else."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from cortexwarp.kernels.explicit import TERMS, StepTerms

SWITCHES = StepTerms._fields[:-1]


def _model(**change):
    """The attributes the switches read, every term on unless ``change`` turns it off."""
    values = dict(elastic_stiffness=1.0, bending_stiffness=0.5, damping=0.1, growth_rate=0.01,
                  elastic_relaxation_time=100.0, bending_relaxation_time=200.0)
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


@pytest.mark.parametrize(
    "change, off",
    [
        ({}, set()),
        ({"elastic_stiffness": 0.0}, {"elastic", "elastic_plasticity"}),
        ({"bending_stiffness": 0.0}, {"bending", "bending_plasticity"}),
        ({"damping": 0.0}, {"damping"}),
        ({"growth_rate": 0.0}, {"growth"}),
        ({"elastic_relaxation_time": math.inf}, {"elastic_plasticity"}),
        ({"bending_relaxation_time": math.inf}, {"bending_plasticity"}),
    ],
)
def test_a_vanishing_constant_turns_off_its_term(change, off):
    terms = StepTerms.of(_model(**change))
    assert {name for name in SWITCHES if not getattr(terms, name)} == off
    assert terms.mixed == 0
