import numpy as np
import pytest

from core.residual import ResidualParams, covered_blood, residual_blood


def views():
    clean = np.full((30, 40, 3), (120, 140, 200), np.uint8)  # pinkish tissue (BGR)
    now = clean.copy()
    now[5:15, 5:20] = (20, 20, 110)  # a pool of dark blood
    now[20:26, 25:35] = (20, 20, 110)  # a blood-red patch that never flowed (a stain)
    age = np.zeros((30, 40), np.int32)
    age[3:17, 3:22] = 7  # where blood once flowed (the pool and its surroundings)
    return age, now, clean


def test_remembered_blood_that_still_covers_the_tissue_is_found():
    age, now, clean = views()
    region = residual_blood(age, now, clean)
    assert region.sum() == 10 * 15 and region[5:15, 5:20].all()
    assert not region[20:26, 25:35].any()  # the stain never flowed: not remembered


def test_cleared_or_hidden_blood_is_not_found():
    age, now, clean = views()
    assert residual_blood(age, clean, clean) is None  # all sucked away
    hidden = np.zeros((30, 40), bool)
    hidden[:, :12] = True
    region = residual_blood(age, now, clean, hidden)
    assert region is not None and not region[:, :12].any()
    assert residual_blood(age, now, clean, params=ResidualParams(min_pixels=200)) is None


def test_shapes_must_agree():
    age, now, clean = views()
    with pytest.raises(ValueError, match="share"):
        residual_blood(age[:10], now, clean)


def test_covered_blood_keeps_every_piece_and_the_region_is_its_largest():
    """Two pools: covered_blood has both (the loop learns its descent over every piece the
    tool passed), residual_blood the larger only (what the next path is planned over)."""
    age, now, clean = views()
    now[20:24, 4:8] = (20, 20, 110)  # a second, smaller pool where blood also flowed
    age[18:26, 2:10] = 3
    covered = covered_blood(age, now, clean)
    assert covered[5:15, 5:20].all() and covered[20:24, 4:8].all()
    assert covered.sum() == 10 * 15 + 4 * 4
    region = residual_blood(age, now, clean, covered=covered)
    assert region.sum() == 10 * 15 and not region[20:24, 4:8].any()
