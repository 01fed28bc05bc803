"""Which of a place's turned starts the detector refines (`DetectParams.turn_finish_top`)."""

from types import SimpleNamespace

import numpy as np
import pytest

import tmpl.detect as detect_mod
from tmpl.detect import Detector, DetectParams
from tmpl.errors import InputError
from tmpl.frames import exp_so3, make_T


def _turns(k):
    """k turns about z by (i + 1) * 360 / (k + 1) degrees, as (k, 4, 4)."""
    return np.stack([make_T(exp_so3([0.0, 0.0, 2 * np.pi * (i + 1) / (k + 1)]), np.zeros(3)) for i in range(k)])


def _screened(trained, monkeypatch, top, gains):
    """The turned starts `_turned_starts` keeps, with distinctive_shares replaced by a table:
    the turn by `turns[i]` gains `gains[i]` over the lead where they differ."""
    det = Detector([trained.path], DetectParams(turn_finish_top=top))
    lead = SimpleNamespace(T_cam_obj=make_T(np.eye(3), np.array([0.0, 0.0, 0.5])))
    turns = _turns(len(gains))
    calls = []

    def fake_shares(model, view, T_a, T_b, params, interior=True):
        i = int(np.argmin([np.abs(T_b - lead.T_cam_obj @ S).sum() for S in turns]))
        calls.append(i)
        return 0.5, 0.5 + gains[i]

    monkeypatch.setattr(detect_mod, "distinctive_shares", fake_shares)
    part = det.parts[0]
    kept = det._turned_starts(lead, turns, part, view=None)
    index = [int(np.argmin([np.abs(T - lead.T_cam_obj @ S).sum() for S in turns])) for T in kept]
    return index, calls


def test_only_the_turns_the_image_prefers_most_are_refined(trained, monkeypatch):
    """Seven turns (a near-round part), two refined: the two whose distinctive points the image
    confirms most against the lead's, best first; a tie keeps the earlier turn."""
    gains = [0.0, -0.2, 0.3, 0.1, 0.3, -0.1, 0.05]
    index, calls = _screened(trained, monkeypatch, 2, gains)
    assert index == [2, 4]
    assert sorted(calls) == list(range(7))  # every turn screened once


def test_every_turn_is_refined_with_zero_or_few_turns(trained, monkeypatch):
    """turn_finish_top 0 refines every turn, unscreened; no more turns than the top: all, unscreened."""
    index, calls = _screened(trained, monkeypatch, 0, [0.0, -0.2, 0.3, 0.1])
    assert index == [0, 1, 2, 3] and calls == []
    index, calls = _screened(trained, monkeypatch, 2, [0.0, 0.3])
    assert index == [0, 1] and calls == []


@pytest.mark.parametrize("bad", [-1, 1.5, "2"])
def test_turn_finish_top_is_a_count(bad):
    with pytest.raises(InputError, match="turn_finish_top"):
        DetectParams(turn_finish_top=bad)
