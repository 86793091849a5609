"""The package's geometry (pbrdf_mitsuba.geometry) against the tests' own
float64 oracle and closed forms: table nodes as direction pairs, the table
frames' axis, and a sphere's pixels under an orthographic camera and a
distant or point light. The frames' Mueller conversions are held to the raw
table by test_rig.py (paper Eq. 6) and to renders by the rig's tests."""

import numpy as np
from reference import Table

from pbrdf_mitsuba import geometry as geo


def test_table_nodes_are_the_inverse_of_the_lookups_coordinates():
    """Directions made from (φd, θd, θh) read back, through the oracle's
    Rusinkiewicz coordinates, as the same angles (away from h = n, where φd
    is undefined), with a toward the light and b its mirror about h."""
    rng = np.random.default_rng(0)
    n = 2000
    phi_d, theta_d, theta_h = rng.uniform(-np.pi, np.pi, n), rng.uniform(0, np.pi / 2, n), rng.uniform(0.01, 1.5, n)
    a, b = geo.rusinkiewicz_directions(phi_d, theta_d, theta_h)
    assert np.allclose(np.linalg.norm(a, axis=0), 1) and np.allclose(np.linalg.norm(b, axis=0), 1)
    back = Table.coords(a, b)
    for got, want in zip(back, (phi_d, theta_d, theta_h)):
        assert np.abs(np.angle(np.exp(1j * (got - want)))).max() < 1e-9


def test_the_table_frames_x_axis_is_perpendicular_to_both_directions():
    """Perpendicular to the plane of a and b (the microfacet's s axis), and
    where a = b, still a unit vector perpendicular to a."""
    rng = np.random.default_rng(1)
    a, b = (geo.normalize(rng.normal(size=(3, 500))) for _ in range(2))
    b[:, :50] = a[:, :50]
    x = geo.table_frame_x(a, b)
    assert np.allclose(np.linalg.norm(x, axis=0), 1)
    assert np.abs(geo.dot(x, a)).max() < 1e-12 and np.abs(geo.dot(x, b)).max() < 1e-12


def test_an_orthographic_camera_sees_the_unit_sphere_under_a_distant_light():
    res = 32
    o, d = geo.orthographic_rays(res)
    g = geo.sphere_pixels(o, d, 1.0, geo.arm_direction(60.0), distant=True)
    c = (np.arange(res) + 0.5) / res * 2 - 1
    x, y = np.meshgrid(c, -c)  # row 0 at the top: y = +1
    inside = (x * x + y * y < 1).ravel()
    assert (g["hit"] == inside).all()
    n = np.stack([x.ravel(), y.ravel(), np.sqrt(np.maximum(1 - x * x - y * y, 0)).ravel()])
    assert np.allclose(g["n"][:, inside], n[:, inside]) and np.allclose(g["x"][:, inside], n[:, inside])
    light = np.array([np.sin(np.radians(60.0)), 0.0, np.cos(np.radians(60.0))])
    assert np.allclose(g["to_light"], light[:, None]) and (g["dist2"] == 1).all()
    assert np.allclose(g["to_camera"], [[0.0], [0.0], [1.0]])
    assert (g["lit"] == (inside & (light @ n > 0) & (n[2] > 0))).all() and 0 < g["lit"].sum() < inside.sum()


def test_a_point_light_is_seen_from_each_hit_point():
    """A perspective ray fan from +z: the light's direction and squared
    distance are measured from each hit point, not from the sphere's centre."""
    rng = np.random.default_rng(2)
    cam, light = np.array([0.0, 0.0, 10.0]), np.array([3.0, 0.0, 2.0])
    d = geo.normalize(rng.uniform(-0.08, 0.08, size=(3, 400)) + np.array([[0.0], [0.0], [-1.0]]))
    g = geo.sphere_pixels(cam, d, 0.5, light)
    hit = g["hit"]
    assert 0 < hit.sum() < hit.size and np.allclose(np.linalg.norm(g["x"][:, hit], axis=0), 0.5)
    to = light[:, None] - g["x"]
    assert np.allclose(g["dist2"], (to * to).sum(0)) and np.allclose(g["to_light"], geo.normalize(to))
    assert np.allclose(g["to_camera"], -d)


def _interior_every_sample(c, light_pos, center, window, s=3):
    """The interior mask by brute force: every pixel's s × s sub-pixel rays traced."""
    rows, cols = window
    offs = (np.arange(s) + 0.5) / s - 0.5
    j, i, b, a = np.meshgrid(np.arange(rows.start, rows.stop), np.arange(cols.start, cols.stop), offs, offs,
                             indexing="ij")
    x, ok = geo.sphere_hit(c.camera.position, c.camera.rays((i + a).ravel(), (j + b).ravel()), center, c.sphere_radius)
    n = (x - center[:, None]) / c.sphere_radius
    ok &= geo.dot(n, geo.normalize(np.asarray(light_pos)[:, None] - x)) > 0
    ok &= geo.dot(n, geo.normalize(c.camera.position[:, None] - x)) > 0
    return ok.reshape(j.shape[0], j.shape[1], s * s).all(-1)


def test_the_interior_mask_traces_sub_pixels_at_its_edges_only_and_loses_none(tmp_path):
    """``photos.interior`` traces sub-pixel rays only near silhouette and
    terminator: it gives the brute-force mask (every pixel's 3 × 3 rays)
    exactly, near and far, with the light from near the camera to grazing,
    through a distorting lens, with the sphere off the image's centre."""
    import dataclasses

    from synthetic import flat_capture

    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba.acquire import photos

    checked = 0
    for radii, grazing in ((400.0, 165.0), (10.0, 140.0)):  # at 10 radii a light at 150° lights nothing seen
        c = cap.load(flat_capture(tmp_path / f"r{radii:g}", [6.0, 45.0, 90.0, 135.0, grazing], res=96,
                                  camera_radii=radii, light_radii=0.8 * radii))
        for distortion in ((0.0, 0.0), (-0.25, 0.08)):
            c.camera = dataclasses.replace(c.camera, distortion=distortion)
            for center in (c.sphere_center, c.sphere_center + 0.15 * c.sphere_radius * c.camera.x_axis):
                window = photos.sphere_window(c, center)
                for pos in c.lights.values():
                    want = _interior_every_sample(c, pos, center, window)
                    got = photos.interior(c, pos, center, window=window)
                    assert want.any() and not want.all(), (radii, distortion, pos)
                    assert np.array_equal(got, want), (radii, distortion, int((got != want).sum()))
                    checked += 1
    assert checked == 40
