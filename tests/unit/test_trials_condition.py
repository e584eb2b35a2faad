"""One meaning of a trial condition (backend/trials/manager.py `condition_settings`): a
simulated study's trial and the live simulator's phantom swap build the same phantom."""

from __future__ import annotations

import dataclasses

import pytest

from backend.config import Settings
from backend.plant import make_plant
from backend.plant.presets import apply_preset
from backend.trials.manager import condition_settings
from backend.trials.protocol import load_protocol, make_schedule


def test_a_study_trial_and_a_live_trial_of_one_condition_build_the_same_phantom():
    # Before: the study replaced only depth and thickness, the live swap also scaled stiffness
    # and rupture force with thickness (a 0.4 mm membrane tore at 0.35 N in a study, 0.175 N live).
    base = apply_preset(Settings.build(env={}), "brain-phantom", None)
    conditions = {t.condition for t in make_schedule(load_protocol("seed001"), 3)}
    assert len(conditions) > 1
    for cond in sorted(conditions, key=lambda c: tuple(c.as_dict().values())):
        study = condition_settings(base, cond).tissue  # what `study simulate` runs
        plant = make_plant("sim", base)  # the live loop's plant: the kernel's phantom command
        plant.set_membrane(cond.membrane_depth_m, cond.membrane_thickness_m)
        assert plant.tissue_cfg == study, cond
        first = study.membranes[0]
        assert first.depth_m == pytest.approx(cond.membrane_depth_m)
        assert first.thickness_m == pytest.approx(cond.membrane_thickness_m)


def test_a_thinner_membrane_tears_at_a_proportionally_lower_force():
    base = apply_preset(Settings.build(env={}), "brain-phantom", None)
    tpl = base.tissue.membranes[0]
    cond = next(iter(make_schedule(load_protocol("seed001"), 3))).condition
    thin = dataclasses.replace(cond, membrane_thickness_mm=tpl.thickness_m * 1e3 / 2)
    got = condition_settings(base, thin).tissue.membranes[0]
    assert got.rupture_force_n == pytest.approx(tpl.rupture_force_n / 2)
    assert got.front_stiffness_n_per_m == pytest.approx(tpl.front_stiffness_n_per_m / 2)
