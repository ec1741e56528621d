"""Model domains: derived from the family samplers, recorded in every shipped card, checked per scenario."""

import json

import numpy as np
import pytest

from planner import load_scenario, sample
from planner.guesses import DEFAULT_MODEL_DIR, model_infos
from planner.learning.card import annotate_domains
from planner.learning.domain import BOXES, DOMAIN_MARGIN, SCALARS, domain_violation, family_domain
from planner.learning.setmodel import ARCHITECTURE

HIDDEN_SEEDS = range(20_000, 20_050)  # beyond the seeds the domains were derived from


@pytest.fixture(scope="module")
def cards():
    """The shipped family models' cards (a general model's domain is its class's: tests/planner/test_general_guess)."""
    return {info.name: info.card for info in model_infos() if info.card["architecture"]["type"] != ARCHITECTURE}


def test_every_shipped_card_records_its_familys_domain(cards):
    for name, card in cards.items():
        domain = card["domain"]
        assert domain["dynamics"] == card["signature"]["dynamics"] and domain["dim"] == card["signature"]["dim"], name
        assert domain["n_agents"] == [card["agents"]] * 2 and domain["horizon"] == [card["horizon"]] * 2, name
        assert domain["n_obstacles"] == [card["signature"]["n_obstacles"]] * 2, name
        assert domain["dt"] == pytest.approx([card["signature"]["dt"]] * 2, rel=1e-12), name
        assert set(SCALARS) | set(BOXES) <= set(domain), name


def test_a_shipped_domain_contains_the_domain_of_fewer_draws_of_its_sampler(cards, family):
    # the card's boxes come from more draws of the same sampler, so they contain these, and the scalars agree
    small = family_domain(family, seeds=20)
    card = next(c for c in cards.values() if c["family"] == family)["domain"]
    for key in ("u_max", "agent_radius_plus_clearance", "agent_separation", "obstacle_radius", "mean_motion"):
        assert small[key] == (None if card[key] is None else pytest.approx(card[key], rel=1e-12)), key
    for box in BOXES:
        if card[box] is None:
            assert small[box] is None
            continue
        assert np.all(np.array(card[box]["low"]) <= small[box]["low"]), box
        assert np.all(np.array(card[box]["high"]) >= small[box]["high"]), box


def test_scenarios_drawn_from_unseen_seeds_lie_in_their_familys_domain(cards, family):
    card = next(c for c in cards.values() if c["family"] == family)["domain"]
    assert [domain_violation(card, sample(family, k)) for k in HIDDEN_SEEDS] == [None] * len(HIDDEN_SEEDS)


def test_the_di2d_1_domain_is_the_samplers_fixed_ends_and_unit_square_of_obstacles(cards):
    domain = cards["di2d-1"]["domain"]
    pad = DOMAIN_MARGIN * 1.0  # the start-to-goal extent is 1 on each axis
    assert domain["start_position"] == {"low": [-pad, -pad], "high": [pad, pad]}
    assert domain["goal_position"] == {"low": [1 - pad, 1 - pad], "high": [1 + pad, 1 + pad]}
    assert domain["u_max"] == [0.1, 0.1] and domain["obstacle_radius"] == [0.1, 0.1]
    assert domain["agent_radius_plus_clearance"] == [0.2, 0.2]
    low, high = domain["obstacle_center"]["low"], domain["obstacle_center"]["high"]
    assert all(-2 * pad < v < 0 for v in low) and all(1 < v < 1 + 2 * pad for v in high)  # uniform in [0, 1]^2


def test_each_quantity_out_of_range_is_named_in_one_line(cards):
    domain = cards["di2d-1"]["domain"]
    base = sample("di2d-1", 0).model_dump(mode="json")
    outside = "outside the model's domain:"
    cases = [
        ({"clearance": 0.2}, "agent_radius + clearance 0.3 outside [0.2, 0.2]"),
        ({"obstacles": [{"center": [0.5, 0.5], "radius": 0.3}]}, "obstacle radius 0.3 outside [0.1, 0.1]"),
        ({"obstacles": [{"center": [0.5, 3.0], "radius": 0.1}]}, f"obstacle centres {outside} y in [3, 3] beyond"),
        ({"agents": [{"start": [0, 0, 0.05, 0], "goal": [1, 1, 0, 0]}]}, f"start velocities {outside} vx in [0.05, 0.05]"),
        ({"agents": [{"start": [0, 0, 0, 0], "goal": [1, 1.5, 0, 0]}]}, f"goals {outside} y in [1.5, 1.5] beyond [0.98, 1.02]"),
    ]
    for change, want in cases:
        why = domain_violation(domain, load_scenario({**base, **change}))
        assert why is not None and why.startswith(want), (change, why)
    assert domain_violation(domain, load_scenario(base)) is None
    assert domain_violation(None, load_scenario({**base, "u_max": 5.0})) is None  # a card without a domain


def test_annotate_domains_writes_the_domain_and_keeps_every_other_field(tmp_path):
    src = DEFAULT_MODEL_DIR / "di2d-1" / "card.json"
    card = json.loads(src.read_text())
    del card["domain"]
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "card.json").write_text(json.dumps(card))
    written = annotate_domains(tmp_path, seeds=5)
    again = json.loads((tmp_path / "m" / "card.json").read_text())
    assert written == {"di2d-1": again["domain"]} and again["domain"] == family_domain("di2d-1", seeds=5)
    assert {k: v for k, v in again.items() if k != "domain"} == card


def test_annotate_domains_leaves_a_general_models_card_as_it_is(tmp_path):
    # a general (set) model's card holds its class's domain, which no family sampler gives
    general = {"name": "di2d-general", "family": "di2d", "class": "di2d", "role": "general",
               "architecture": {"type": ARCHITECTURE}, "domain": {"dynamics": "double_integrator", "dim": 2}}
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "card.json").write_text(text := json.dumps(general))
    assert annotate_domains(tmp_path, seeds=5) == {}
    assert (tmp_path / "g" / "card.json").read_text() == text
