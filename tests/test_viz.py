"""Seeing responses: the scene against kinematics and the response's own diagnostics, the convex
hull against scipy, the PNG plots, ``anticipax view`` and ``anticipax plot``, and the standalone
viewer page in headless Chromium (console clean, WebGL drawn and lit, scrubbing, the ghost and the
camera change the picture) and its stills.

The responses are the demo's (the ``demo_run`` fixture runs ``anticipax demo`` once per session)."""

import dataclasses
import os

import numpy as np
import pytest
from scipy.spatial import ConvexHull

import jax.numpy as jnp
import reference

import anticipax as ax
from anticipax import viz
from anticipax._src.threat import threat_position



@pytest.fixture(scope="module")
def demo(demo_run):
    root, r = demo_run
    assert r.returncode == 0, r.stderr
    return root / "demo"


@pytest.fixture(scope="module")
def loaded(demo):
    return [ax.load_response(demo / f"response_{k}.npz", with_context=True) for k in range(3)]


@pytest.fixture(scope="module")
def scenes(loaded):
    return [viz.make_scene(c, r, clip, label=f"response {k}") for k, (r, c, clip) in enumerate(loaded)]


def _area(h):
    x, y = h[:, 0], h[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_convex_hull_matches_scipy(rng):
    for n in (3, 4, 8, 20, 200):
        pts = rng.normal(size=(n, 2))
        h, ref = viz.convex_hull(pts), ConvexHull(pts)
        assert {tuple(p) for p in h} == {tuple(p) for p in pts[ref.vertices]}
        assert _area(h) == pytest.approx(ref.volume, rel=1e-12)  # counter-clockwise: positive area
    # repeated and collinear points: the hull keeps the extremes only
    line = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [1.0, 1.0]])
    assert {tuple(p) for p in viz.convex_hull(line)} == {(0.0, 0.0), (2.0, 2.0)}


def test_phases_follow_the_timeline():
    """Hit with a startle, hit without one (the sustained phase starts at the appearance), miss."""
    b = lambda x: np.asarray(x)
    tl = ax.Timeline(appear_s=b(0.3), settle_s=b(0.4), startle_s=b(0.38), sustain_s=b(0.7), contact_s=b(0.8),
                     release_s=b(0.95), end_s=b(1.55), startle_on=b(True), late=b(False), compressed=b(False),
                     active=b(True))
    got = [(p.name, p.start_s, p.end_s) for p in viz.phases(tl)]
    assert got == [("appearance", 0.3, 0.3), ("startle", 0.3, 0.38), ("sustained", 0.38, 0.8), ("contact", 0.8, 0.8),
                   ("hold", 0.8, 0.95), ("recovery", 0.95, 1.55)]
    quiet = dataclasses.replace(tl, startle_on=b(False))
    assert [(p.name, p.start_s) for p in viz.phases(quiet)][:2] == [("appearance", 0.3), ("sustained", 0.3)]
    assert [p.name for p in viz.phases(dataclasses.replace(tl, active=b(False)))] == ["appearance"]


def test_a_thrown_object_is_drawn_from_its_appearance_until_it_lands():
    """A ballistic path extends below the ground before the object appears and after it lands:
    it is drawn from the appearance until its centre goes under the floor."""
    from anticipax._src.viz.scene import _ball

    times = np.arange(0.0, 3.0, 1 / 30)
    th = ax.Threat([3.0, 1.0, 0.0], [-4.0, 3.0, 0.0], 0.1, 0.5, 0.5, gravity=True)
    tl = ax.Timeline(*(np.asarray(x) for x in (0.5, 0.6, 0.58, 0.9, 1.0, 1.2, 1.8)), *(np.asarray(b) for b in (True, False, False, True)))
    ball, after = _ball(th, times, tl, np.zeros((len(times), 2, 3)), 0.0)
    shown = np.flatnonzero(np.all(np.isfinite(ball), axis=1))
    assert shown[0] == np.argmin(np.abs(times - 0.5)) and np.all(np.diff(shown) == 1)
    path = np.asarray(threat_position(th, times))
    np.testing.assert_allclose(ball[shown], path[shown], atol=1e-12)
    assert path[: shown[0], 1].min() < -0.05  # the path before the appearance is under the floor: not drawn
    assert ball[shown, 1].min() >= -0.05 and path[shown[-1] + 1, 1] < -0.05
    assert not after[times <= 1.0].any() and after[times > 1.0 + 1e-9].all()


def test_scene_agrees_with_kinematics_and_the_response(loaded, scenes):
    """What is drawn is what was computed: joints are FK of the output motion; in the frames where
    the response holds both feet, the margin is the response's own and the support hull has the
    area scipy gives its bearing points; the offsets from the clip are zero outside the response;
    the ball is on the threat's path while it flies. The demo's archives are float32 and the scene
    is computed in float64, so the tolerance is float32 rounding: 2e-6 m (2e-6 m^2 for areas)."""
    tol = 2e-6
    for (r, c, _), s in zip(loaded, scenes):
        np.testing.assert_allclose(s.joints, np.asarray(ax.fk(c, r.motion)), atol=tol)
        w0, held = int(r.window_start), np.asarray(r.planted)
        frames = w0 + np.flatnonzero(held)
        assert frames.size >= 5
        np.testing.assert_allclose(s.margin_m[frames], np.asarray(r.margin_m)[held], atol=tol)
        pts, mask = np.asarray(r.support_polygon.points), np.asarray(r.support_polygon.mask)
        for k in np.flatnonzero(held)[::5]:
            assert _area(s.hulls[w0 + k]) == pytest.approx(ConvexHull(pts[k][mask[k]]).volume, abs=tol)
        assert np.all(s.planted[frames])
        tl = r.timeline
        # before the appearance the response is the clip's own frames, bit for bit; after the
        # return it is the clip resumed behind its clock, interpolated in float32 by the program
        # and in float64 by the scene: float32 rounding of a slerp (1e-3 degree, 2e-5 rad)
        before, after = s.times_s < float(tl.appear_s), s.times_s > float(tl.end_s) + 1e-9
        assert np.max(s.offsets_deg[before]) < 1e-6 and np.max(s.offsets_deg[after], initial=0.0) < 1e-3
        assert np.max(s.offsets_deg) > 5.0
        assert np.count_nonzero(s.key == 2) == 1
        assert abs(s.times_s[s.impact_frame] - float(tl.contact_s)) <= 0.5 * r.motion.frame_time_s + 1e-9
        flying = np.all(np.isfinite(s.ball), axis=1)
        assert flying.any() and not flying[s.times_s < float(tl.appear_s) - 1e-9].any()
        np.testing.assert_allclose(s.ball[flying], np.asarray(threat_position(r.threat, s.times_s[flying])), atol=1e-5)
        starts = [p.start_s for p in s.phases]
        assert [p.name for p in s.phases][0] == "appearance" and starts == sorted(starts)
        assert s.phases[-1].name == "recovery" and s.phases[-1].end_s == pytest.approx(float(tl.end_s))


def _pixels(png) -> np.ndarray:
    """A PNG's pixels, 0 to 1."""
    from browser import pixels

    return pixels(png) / 255.0


def test_plots_are_pictures_that_differ_between_responses(scenes, tmp_path):
    a = viz.plot_response(scenes[0], tmp_path / "a", "r0")
    b = viz.plot_response(scenes[1], tmp_path / "b", "r1")
    assert [os.path.basename(p) for p in a] == ["r0_filmstrip.png", "r0_balance.png", "r0_offsets.png"]
    for pa, pb in zip(a, b):
        ia, ib = _pixels(pa), _pixels(pb)
        assert ia.std() > 0.05 and ib.std() > 0.05, (pa, pb)  # not a blank page
        assert ia.shape != ib.shape or np.mean(np.abs(ia - ib)) > 1e-3, (pa, pb)
    summaries = [dict(s.metrics, hit=s.hit) for s in scenes]
    m = viz.metrics_plot(summaries, tmp_path / "metrics.png")
    assert _pixels(m).std() > 0.05
    with pytest.raises(ValueError, match="no clip to compare with"):
        viz.offsets_plot(dataclasses.replace(scenes[0], offsets_deg=None), tmp_path / "x.png")


def test_view_and_plot_commands(demo, loaded, tmp_path, cli):
    page = tmp_path / "two.html"
    assert cli("view", demo / "response_0.npz", demo / "response_1.npz", "--html", page)[0] == 0
    text = page.read_text()
    assert "<script src" not in text and "<link" not in text and "import(" not in text  # nothing fetched
    assert text.count('"label":') == 2
    rc, out, err = cli("view", demo, "--first", 1, "--limit", 1, "--html", page)  # the page exists: refused
    assert rc == 2 and "exists already; give --force" in err and page.read_text() == text
    rc, out, _ = cli("view", demo, "--first", 1, "--limit", 1, "--html", page, "--force")
    assert rc == 0 and "showing responses 2 to 2 of 3" in out and page.read_text().count('"label":"response_1"') == 1
    assert cli("plot", demo / "response_2.npz", "--out", tmp_path / "p")[0] == 0
    assert sorted(os.listdir(tmp_path / "p")) == ["response_2_balance.png", "response_2_filmstrip.png",
                                                  "response_2_offsets.png"]
    assert cli("plot", demo, "--out", tmp_path / "d")[0] == 0
    assert _pixels(str(tmp_path / "d" / "metrics.png")).std() > 0.05
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.npz").write_text("not an archive")
    loaded[0][0].save(tmp_path / "bare.npz")  # no character, no clip
    fresh = tmp_path / "fresh.html"  # each case fails on its own error, not on an existing page
    for args, words in ((["view", str(tmp_path / "nope.npz"), "--html", str(fresh)], "nope.npz: no such file"),
                        (["view", str(tmp_path / "empty"), "--html", str(fresh)], "no response archives"),
                        (["plot", str(tmp_path / "junk.npz")], "junk.npz: not a numpy archive"),
                        (["view", str(tmp_path / "bare.npz"), "--html", str(fresh)], "bare.npz: saved without its character"),
                        (["view", str(demo), "--per-page", "0", "--html", str(fresh)], "--per-page must be"),
                        (["view", str(demo), "--time", "nan", "--html", str(fresh)], "--time must be"),
                        (["view", str(demo), "--first", "7", "--html", str(fresh)], "there are only 3 responses")):
        rc, _, err = cli(*args)
        assert rc == 2, args
        assert words in err and len(err.strip().splitlines()) == 1, (args, err)


#: the viewer's body colours, left, right and middle (viewer.js SIDE_COLOURS), and luma weights
SIDES = np.array([[0x46, 0x6E, 0xC8], [0xE1, 0x78, 0x28], [0x78, 0x7C, 0x84]])
LUMA = np.array([0.299, 0.587, 0.114])


def test_the_ghost_is_the_clip(loaded, scenes):
    """The ghost is the clip as the response plays it (the clip's own frames, and after the return
    the clip resumed from where the character stands, ``respond.played_clip``), as the body model
    places its capsules; the page sends it for the frames where it is apart from the response:
    before the object appears and after the return the two coincide (to float32 rounding) and
    nothing is sent."""
    from anticipax._src.body import capsule_segments
    from anticipax._src.viz.scene import _one_dtype

    for (r, c, clip), s in zip(loaded, scenes):
        c64, clip64 = _one_dtype((c, clip))
        # the played clip from the numpy reference: the clip's frames, and the resumed ones from the end
        r_root, r_rot = reference.resumed_clip(clip64, float(r.resume_delay_s), np.asarray(r.root_shift_m))
        later = s.times_s >= float(r.timeline.end_s)
        root = np.where(later[:, None], r_root, np.asarray(clip64.root_positions))
        rot = np.where(later[:, None, None], r_rot, np.asarray(clip64.rotations))
        played = ax.Pose(jnp.asarray(root), jnp.asarray(rot))
        np.testing.assert_allclose(s.ghost, np.asarray(capsule_segments(c64, *ax.fk_transforms(c64, played))), atol=1e-9)
        data = viz.scene_json(s)
        a, b = data["ghost_from"], data["ghost_to"]
        assert a > 0 and b > a and len(data["ghost"]) == (b - a) * s.capsules[0].size
        assert s.times_s[a] > float(r.timeline.appear_s) - 1e-9
        outside = np.r_[0:a, b:s.num_frames]
        np.testing.assert_allclose(s.ghost[outside], s.capsules[outside], atol=1e-3)
        assert np.abs(s.ghost[a] - s.capsules[a]).max() > 1e-3


def test_viewer_page_in_headless_chromium(demo, scenes, tmp_path):
    """The demo's page (three responses side by side, under 1.5 MB) loads with the network off,
    asks for nothing but itself and logs no error; every panel is drawn by WebGL (three.js, the
    bundled revision) with lit, shaded bodies: against a flat-colour render of the same frame, each
    body colour's pixels spread in brightness (luma standard deviation over 5 of 255, the flat
    render's under 1) and few (under 20 %) keep the flat colour. Scrubbing the timeline and
    playing change the picture; the clip's ghost and the camera toggle, the following camera
    aiming at the pelvis of the frame shown and the fixed one at the impact; a one-per-page view
    of two responses pages to the second."""
    from browser import browser_page, open_viewer, panel

    from anticipax._src.viz.html import _asset

    revision = _asset("vendor/three.min.js").split("three.js 0.", 1)[1].split(".", 1)[0]
    assert (demo / "view.html").stat().st_size < 1.5e6
    viz.write_viewer(tmp_path / "paged.html", scenes[:2], per_page=1, title="paged")
    v = "window.anticipaxViewer"
    with browser_page() as (page, errors, requests):
        open_viewer(page, demo / "view.html")
        assert page.evaluate(f"{v}.webgl") and page.evaluate(f"{v}.three") == revision
        assert page.locator("#panels canvas").count() == 3
        page.evaluate(f"{v}.seek(0.1)")  # before the object appears: no ghost apart from the body
        for i in range(3):
            page.evaluate(f"{v}.setShading('flat')")
            flat = panel(page, i)
            page.evaluate(f"{v}.setShading('lit')")
            lit = panel(page, i)
            near = np.abs(flat[:, :, None, :] - SIDES).max(-1) <= 3  # (H, W, side)
            assert near.any(-1).mean() > 0.01, i  # the body covers more than 1 % of the panel
            seen = [k for k in range(3) if near[..., k].sum() >= 200]
            assert len(seen) >= 2, (i, seen)
            for k in seen:
                m = near[..., k]
                assert (flat[m] @ LUMA).std() < 1.0 and (lit[m] @ LUMA).std() > 5.0, (i, k)
                assert np.mean(np.abs(lit[m] - SIDES[k]).max(-1) <= 3) < 0.2, (i, k)

        page.evaluate(f"{v}.seek(0)")
        before = panel(page)
        box = page.locator("#timeline").bounding_box()
        page.mouse.click(box["x"] + 0.45 * box["width"], box["y"] + 0.5 * box["height"])
        t = page.evaluate(f"{v}.time()")
        assert t == pytest.approx(0.45 * page.evaluate(f"{v}.duration()"), abs=0.05)
        assert np.mean(np.any(np.abs(before - panel(page)) > 25, axis=-1)) > 0.002
        assert "frame" in page.locator(".panel .info").first.inner_text()
        page.keyboard.press("Space")  # plays: the clock passes 0.1 s (a frame can take long on a loaded machine)
        page.wait_for_function(f"{v}.time() > {t + 0.1}", timeout=15000)
        page.keyboard.press("Space")  # pauses: the clock stops
        paused = page.evaluate(f"{v}.time()")
        page.wait_for_timeout(300)
        assert page.evaluate(f"{v}.time()") == paused

        s = scenes[0]
        k = s.impact_frame + 6  # after the impact the response and the clip are apart
        page.evaluate(f"{v}.seek({s.times_s[k]})")
        shown = panel(page)
        page.click("#ghost")
        assert not page.is_checked("#ghost")
        assert np.mean(np.any(np.abs(shown - panel(page)) > 25, axis=-1)) > 0.005
        page.click("#ghost")

        late = s.num_frames - 1  # the clip has walked on from the impact
        page.evaluate(f"{v}.seek({s.times_s[late]})")
        follow = panel(page)
        pelvis = s.joints[late, s.pelvis]
        aim = [pelvis[0], s.floor_m + 0.5 * s.stature_m, pelvis[2]]
        np.testing.assert_allclose(page.evaluate(f"{v}.cameraTarget(0)"), aim, atol=1e-4)
        page.click("#follow")
        np.testing.assert_allclose(page.evaluate(f"{v}.cameraTarget(0)"), viz.scene_json(s)["target"], atol=1e-6)
        assert np.hypot(*(np.subtract(aim, viz.scene_json(s)["target"])[[0, 2]])) > 0.3
        assert np.mean(np.any(np.abs(follow - panel(page)) > 25, axis=-1)) > 0.01

        open_viewer(page, tmp_path / "paged.html")
        assert page.locator(".panel .title").all_inner_texts() == ["response 0"]
        page.click("#next")
        assert page.locator(".panel .title").all_inner_texts() == ["response 1"]
        assert "samples 2–2 of 2" in page.inner_text("#page")
    assert errors == []
    assert set(requests) == {(demo / "view.html").as_uri(), (tmp_path / "paged.html").as_uri()}


def test_a_still_of_the_viewer(demo, tmp_path, cli, monkeypatch):
    """``anticipax view --png`` renders the page at ``--time`` through headless Chromium: a PNG
    of the size still_size gives, a different picture at another time, the controls hidden; with
    no Chromium, a one-line error before any work."""
    from browser import chromium, pixels

    from anticipax._src.viz.still import still_size

    chromium()
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    rc, out, err = cli("view", demo, "--png", a, "--time", 0.8)
    assert rc == 0 and "wrote" in out, err
    rc, _, err = cli("view", demo / "response_0.npz", "--png", b, "--time", 0.2)
    assert rc == 0, err
    pa, pb = pixels(str(a)), pixels(str(b))
    assert pa.shape[:2] == still_size(3)[::-1] and pb.shape[:2] == still_size(1)[::-1]
    body = np.abs(pa[:, :, None, :] - SIDES).max(-1).min(-1) <= 40  # shaded body colours
    assert body.mean() > 0.005
    rc, _, err = cli("view", demo, "--png", a, "--time", 0.8)
    assert rc == 2 and "exists already" in err
    monkeypatch.setenv("ANTICIPAX_CHROMIUM", "no-such-browser")
    rc, _, err = cli("view", demo, "--png", tmp_path / "c.png")
    assert rc == 2 and "ANTICIPAX_CHROMIUM='no-such-browser': no such program" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "c.png").exists()


@pytest.mark.parametrize("rig", ["humanoid3d", "cmu-iclone", "bandai"])
def test_no_drawn_bone_is_longer_than_a_limb_segment(rig):
    """On every rig family of the shared data, the bones the filmstrip and the viewer draw are
    at most as long as the rig's longest limb segment (upper arm, forearm, thigh or shin) in every
    frame of a clip: helper joints above the pelvis, such as the Bandai rig's root at the floor,
    are not drawn. On the Bandai rig the bone left out is longer than any limb segment, so drawing
    it would fail."""
    from conftest import shared_path
    from anticipax._src.viz.scene import drawn_bones

    if rig == "humanoid3d":
        character, clip = ax.load_default()
    else:
        path = {"cmu-iclone": ("cmu-iclone", "002_01.bvh"),
                "bandai": ("bandai", "dataset-2_walk_normal_001.bvh")}[rig]
        character, clip = ax.load_bvh(shared_path(*path))
    _, p = ax.fk_transforms(character, clip)
    p = np.asarray(p)
    ends = np.asarray(ax.end_site_positions(character, clip))
    parents = np.asarray(character.skeleton.parents)
    end_parents = np.asarray(character.skeleton.end_site_parents, int)
    r = character.rig
    segments = [(r.upper_arms[s], r.forearms[s]) for s in range(2)] + [(r.forearms[s], r.hands[s]) for s in range(2)]
    segments += [(r.thighs[s], r.shins[s]) for s in range(2)] + [(r.shins[s], r.feet[s]) for s in range(2)]
    longest = max(np.linalg.norm(p[:, b] - p[:, a], axis=-1).max() for a, b in segments)
    bone, end = drawn_bones(character)
    lengths = np.linalg.norm(p - p[:, np.maximum(parents, 0)], axis=-1)  # (T, J)
    end_lengths = np.linalg.norm(ends - p[:, end_parents], axis=-1)  # (T, E)
    too_long = [(character.joint_names[j], float(lengths[:, j].max())) for j in np.flatnonzero(bone)
                if lengths[:, j].max() > longest + 1e-6]
    too_long += [(f"end site of {character.joint_names[end_parents[e]]}", float(end_lengths[:, e].max()))
                 for e in np.flatnonzero(end) if end_lengths[:, e].max() > longest + 1e-6]
    assert not too_long, (longest, too_long)
    if rig == "bandai":
        left_out = [j for j in np.flatnonzero(~bone) if parents[j] >= 0]
        assert left_out and max(lengths[:, j].max() for j in left_out) > longest


def test_the_bundled_three_is_the_pinned_release():
    """The three.js the page inlines is the release tools/three pins (package.json and its lock),
    with three.js's MIT licence at its head, and it defines everything the viewer takes from it."""
    import json
    import pathlib
    import re

    from anticipax._src.viz.html import _asset

    tools = pathlib.Path(__file__).parents[1] / "tools" / "three"  # beside tests/ in the repository
    pinned = json.loads((tools / "package.json").read_text())["devDependencies"]["three"]
    locked = json.loads((tools / "package-lock.json").read_text())["packages"]["node_modules/three"]["version"]
    bundle, viewer = _asset("vendor/three.min.js"), _asset("viewer.js")
    assert pinned == locked and bundle.startswith(f"/* three.js {pinned} (https://threejs.org)")
    assert "The MIT License" in bundle[:2000] and "Copyright © 2010-" in bundle[:2000]
    used = set(re.findall(r"THREE\.([A-Za-z0-9]+)", viewer))
    entry = (tools / "entry.js").read_text()
    exported = set(re.findall(r"\b([A-Z][A-Za-z0-9]+)\b", entry.split("export {", 1)[1].split("}", 1)[0]))
    assert used and used <= exported, sorted(used - exported)
