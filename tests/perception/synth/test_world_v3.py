"""World v3: organic street networks, narrow roads, roadside thickets, meadows, a drive that
wanders across its lane."""

from __future__ import annotations

import numpy as np
import pytest

from perception.synth.streets import StreetStyle, generate_network
from perception.synth.world import (
    PRESETS,
    WORLD_V3_PRESETS,
    World,
    WorldConfig,
    wander,
    with_overrides,
)


def _arm_angles(net, node: int) -> np.ndarray:
    """Directions (radians) in which the streets at ``node`` leave it, over their first 8 m."""
    out = []
    for ei, leaves in net.incident(node):
        p = net.edges[ei].pts if leaves else net.edges[ei].pts[::-1]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        q = np.array([np.interp(8.0, s, p[:, 0]), np.interp(8.0, s, p[:, 1])])
        d = q - p[0]
        out.append(np.arctan2(d[1], d[0]))
    return np.sort(np.array(out))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_organic_network_meets_at_oblique_angles_never_too_sharp(seed: int) -> None:
    style = StreetStyle(layout="organic", curve_prob=0.0, culdesac_prob=0.0)
    net = generate_network(style, np.random.default_rng(seed), 500.0)
    inner = [k for k in range(len(net.nodes)) if net.degree(k) >= 3]
    assert inner, "an organic network has junctions"
    gaps, off_grid = [], 0
    for k in inner:
        a = _arm_angles(net, k)
        g = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
        gaps.extend(g.tolist())
        # Right-angle grids have every gap near 90 or 180 degrees; organic ones do not.
        dev = np.abs(((np.rad2deg(g) + 45) % 90) - 45)
        off_grid += int(np.any(dev > 15))
    assert np.rad2deg(min(gaps)) >= style.min_junction_deg - 1.0
    assert off_grid >= len(inner) // 2
    # Connected: every node reaches node 0 over the streets.
    seen, todo = {0}, [0]
    while todo:
        k = todo.pop()
        for ei, _ in net.incident(k):
            e = net.edges[ei]
            for m in (e.a, e.b):
                if m not in seen:
                    seen.add(m)
                    todo.append(m)
    assert len(seen) == len(net.nodes)
    assert any(e.stub for e in net.edges), "streets leave the world"


def test_grid_layout_is_the_default_and_unknown_layouts_are_refused() -> None:
    assert StreetStyle().layout == "grid" and WorldConfig().layout == "grid"
    with pytest.raises(ValueError, match="layout"):
        generate_network(StreetStyle(layout="spiral"), np.random.default_rng(0), 500.0)


def test_v3_presets_have_narrow_roads_without_parking_lanes_in_the_country() -> None:
    assert set(WORLD_V3_PRESETS) <= set(PRESETS)
    rural = PRESETS["rural"]
    assert rural.parking_prob == 0.0 and rural.four_lane_prob == 0.0
    lo, hi = (2 * w for w in rural.lane_width_m)
    assert lo >= 3.4 and hi <= 4.8  # the real sequence-10 carriageways are 3.4-4.6 m
    assert all(PRESETS[p].layout == "organic" and PRESETS[p].roadside_veg_prob > 0
               for p in WORLD_V3_PRESETS)  # fmt: skip


def test_wander_drifts_sideways_within_its_amplitude() -> None:
    path = np.column_stack([np.linspace(0.0, 400.0, 1601), np.zeros(1601)])
    out = wander(path, np.random.default_rng(3), 0.5)
    assert np.allclose(out[:, 0], path[:, 0], atol=1e-6)
    off = out[:, 1]
    assert np.abs(off).max() <= 0.5 + 1e-9
    assert off.max() - off.min() > 0.4  # it really moves across the lane
    heading = np.rad2deg(np.arctan2(np.gradient(off), np.gradient(out[:, 0])))
    assert np.abs(heading).max() > 0.5  # so the car's heading turns against the road's


@pytest.fixture(scope="module")
def village_pair() -> tuple[World, World]:
    """One small village world with and without its roadside thickets and drift."""
    cfg = with_overrides(PRESETS["village"], roadside_veg_prob=1.0, wander_m=0.4, margin_m=30.0)
    plain = with_overrides(cfg, roadside_veg_prob=0.0, wander_m=0.0)
    return World.generate(cfg, 5, size_m=260.0), World.generate(plain, 5, size_m=260.0)


def test_roadside_thickets_line_the_streets(village_pair: tuple[World, World]) -> None:
    import cv2

    def roadside_vegetation(w: World) -> float:
        """Share of the 1-4 m band beside the street (road, parking, sidewalk) that is
        vegetation in the truth."""
        street = np.isin(w.ground, [40, 44, 48]).astype(np.uint8)
        d = cv2.distanceTransform(1 - street, cv2.DIST_L2, 5) * w.frame.res
        band = (d >= 1.0) & (d <= 4.0)
        return float((w.truth[band] == 15).mean())

    veg, plain = village_pair
    assert roadside_vegetation(veg) > roadside_vegetation(plain) + 0.2
    # The thickets never stand on the road.
    assert ((veg.ground == 40) & (veg.truth == 15)).mean() < 0.002


def test_the_drive_is_not_on_the_lane_axis(village_pair: tuple[World, World]) -> None:
    veg, _ = village_pair
    a = veg.drive(300, np.random.default_rng(1))
    b = World(veg.mesh, with_overrides(veg.config, wander_m=0.0), veg.seed, veg.size_m,
              veg.frame, veg.network, veg.ground, veg.raised, veg.truth).drive(
                  300, np.random.default_rng(1))  # fmt: skip
    lateral = np.hypot(*(a[:, :2, 3] - b[:, :2, 3]).T)
    assert 0.05 < np.median(lateral) <= 0.45
    on_road = veg.on_road(a[:, 0, 3], a[:, 1, 3])
    assert on_road.mean() > 0.97


def test_a_small_world_still_gets_an_organic_network() -> None:
    # A 300 m world of rural junctions ~130 m apart holds fewer than four of them: the
    # junctions move closer instead of the world failing (as sequence 12 once did).
    style = PRESETS["rural"].street_style()
    for seed in range(6):
        net = generate_network(style, np.random.default_rng(seed), 300.0)
        assert len([e for e in net.edges if not e.stub]) >= 3


def test_kerb_fences_line_the_streets_and_keep_the_layout() -> None:
    """World v3.4: fences right behind the kerb, never on the road or across a driveway, drawn
    from their own stream, so the streets, parcels and buildings stay those of the same world
    without them."""
    import cv2

    cfg = with_overrides(PRESETS["village"], roadside_fence_prob=1.0, margin_m=30.0)
    fenced = World.generate(cfg, 5, size_m=260.0)
    plain = World.generate(with_overrides(cfg, roadside_fence_prob=0.0), 5, size_m=260.0)

    def kerb_fence(w: World) -> float:
        """Share of the non-road cells within 1 m of the road that are fence in the truth."""
        road = (w.ground == 40).astype(np.uint8)
        d = cv2.distanceTransform(1 - road, cv2.DIST_L2, 5) * w.frame.res
        band = (d > 0) & (d <= 1.0)
        return float((w.truth[band] == 14).mean())

    assert kerb_fence(fenced) > kerb_fence(plain) + 0.1
    # The new fence cells stand on the verge, the sidewalk or a parcel's street edge, almost
    # never on the road or on paved ground (driveways, parking, passages reach the street
    # through gaps).
    new = (fenced.truth == 14) & (plain.truth != 14)
    paved = np.isin(fenced.ground, [40, 44, 49])
    assert new.sum() > 5000 and (new & paved).sum() < 0.01 * new.sum()
    np.testing.assert_array_equal(fenced.truth == 13, plain.truth == 13)
    np.testing.assert_array_equal(fenced.ground, plain.ground)
