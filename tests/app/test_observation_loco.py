"""Leave-one-clip-out (app.lab.observation_loco) on the two shortest real clips, at a test
size: one model per clip, each trained without it, both scored on it beside the default."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.lab.observation_loco import flagged_over_clip, run_leave_one_clip_out, table
from core import PipelineConfig
from core.observation import load_model
from tests.samples import SHARED, missing

CLIPS = ("lap_smoke_nobleed_desmoke-lap_input9.avi", "robotic_suturing_endovis_2hz_intel.mp4")


@pytest.fixture(scope="module")
def clips() -> list[Path]:
    paths = [SHARED / "data" / "real" / name for name in CLIPS]
    for path in paths:
        if not path.is_file():
            missing(f"no real clip {path}")
    return paths


@pytest.mark.slow
def test_each_clip_is_scored_by_a_model_that_never_saw_it(clips, tmp_path: Path) -> None:
    lines: list[str] = []
    result = run_leave_one_clip_out(clips, negatives=(CLIPS[0],), sequences=2, frames=5,
                                    iterations=20, weights_dir=tmp_path, on_step=lines.append)
    rows = {row["clip"]: row for row in result["rows"]}
    assert sorted(rows) == sorted(CLIPS)
    models = []
    for clip in clips:
        path = tmp_path / f"observation-without-{clip.stem}.npz"
        assert json.loads(path.with_suffix(".json").read_text())["held_out"] == clip.name
        models.append(load_model(path))
    assert not np.array_equal(models[0].w1, models[1].w1)  # trained on different data
    smoke, stills = rows[CLIPS[0]], rows[CLIPS[1]]
    assert smoke["negative"] and not stills["negative"]
    assert "flagged_mean_pct" in smoke["held_out"] and "flagged_mean_pct" not in stills["held_out"]
    # The smoke clip's stills are not video: its composite is not scored (composite_bench).
    assert smoke["default"]["composite_iou"] is smoke["held_out"]["composite_iou"] is None
    for scores in (stills["default"], stills["held_out"]):
        assert 0.0 <= scores["composite_iou"] <= 1.0
    # The default's share flagged is what the detector over the whole clip gives.
    again = flagged_over_clip(clips[0], PipelineConfig())
    assert again["frames"] == smoke["default"]["frames"] == 50
    assert again["flagged_mean_pct"] == pytest.approx(smoke["default"]["flagged_mean_pct"])
    assert result["mean_composite_iou"]["held_out"] == pytest.approx(
        stills["held_out"]["composite_iou"])
    text = table(result)
    assert all(f"`{name}`" in text for name in CLIPS) and "**mean**" in text
    assert any("compositing" in line for line in lines)


def test_one_clip_is_not_enough() -> None:
    with pytest.raises(ValueError, match="at least 2 clips"):
        run_leave_one_clip_out([Path("a.mp4")])
