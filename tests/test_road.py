"""Tests of diffsusp.road (docs/model.md section 2: ISO 8608 roads and wheel inputs)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special

from diffsusp.core import road
from diffsusp.errors import ConfigError

N1, N2 = 0.011, 2.83
LONG = dict(length_m=1000.0, ds_m=0.1, fade_m=0.0)  # Nyquist 5 /m > 2.83 /m; 10 001 points, FFT 16 384
KEYS = jax.random.split(jax.random.key(7), 64)


def _batch(road_class="B", **kw):
    args = {**LONG, **kw}
    fn = jax.jit(jax.vmap(lambda k: road.iso8608_tracks(k, road_class, **args)))
    return np.asarray(fn(KEYS)[0])  # (64, 2, N)


@pytest.fixture(scope="module")
def batch_b():
    return _batch("B")


def _bessel_coherence(b, n1=N1, n2=N2):
    """Correlation at lateral lag b of the isotropic 2D band field, via its Hankel transform."""
    num = integrate.quad(lambda r: r**-2 * special.j0(2 * np.pi * r * b), n1, n2, limit=500)[0]
    return num / (1 / n1 - 1 / n2)


def test_class_table_and_closed_form():
    assert road.ISO_CLASSES["A"] == pytest.approx(16e-6) and road.ISO_CLASSES["H"] == pytest.approx(262144e-6)
    assert road.class_roughness("B") == pytest.approx(64e-6) and road.N0_PER_M == 0.1
    assert np.sqrt(road.band_variance(64e-6)) == pytest.approx(7.61e-3, abs=0.005e-3)
    assert np.sqrt(road.band_variance(64e-6, 0.1, 2.83)) == pytest.approx(2.48e-3, abs=0.005e-3)


@pytest.mark.parametrize("surface", [False, True])
@pytest.mark.parametrize("length_m,ds_m,n1,n2", [(60.0, 0.05, N1, N2), (1000.0, 0.1, 0.1, N2), (10.0, 0.1, N1, 5.0)])
def test_bin_powers_sum_exactly_to_closed_form(surface, length_m, ds_m, n1, n2):
    _, m = road._grid(length_m, ds_m, n1, n2)  # the last case reaches the (real) Nyquist bin
    p, rho = road._bin_powers(m, ds_m, n1, n2, surface, 2.4)
    expected = road.band_variance(1.0, n1, n2) * (np.pi / 2 if surface else 1.0)
    assert p.sum() == pytest.approx(expected, rel=1e-12)
    assert np.all(p >= 0) and np.all(np.abs(rho) <= 1)


@pytest.mark.parametrize("road_class,n1", [("B", 0.011), ("D", 0.011), ("B", 0.1)])
def test_generated_variance_matches_band_variance(road_class, n1, batch_b):
    h = batch_b if (road_class, n1) == ("B", 0.011) else _batch(road_class, n_min_per_m=n1)
    ratio = np.mean(h**2) / road.band_variance(road.class_roughness(road_class), n1, N2)
    assert ratio == pytest.approx(1.0, abs=0.05)


def test_periodogram_slope_is_minus_two(batch_b):
    n_pts = batch_b.shape[-1]
    spec = np.mean(np.abs(np.fft.rfft(batch_b * np.hanning(n_pts), axis=-1)) ** 2, axis=(0, 1))
    n = np.fft.rfftfreq(n_pts, d=LONG["ds_m"])
    band = (n > 0.05) & (n < 1.5)
    slope = np.polyfit(np.log(n[band]), np.log(spec[band]), 1)[0]
    assert slope == pytest.approx(-2.0, abs=0.1)


def test_keys_determinism_and_track_independence(batch_b):
    a = road.iso8608_tracks(KEYS[0], "B", **LONG)
    b = road.iso8608_tracks(KEYS[0], "B", **LONG)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_allclose(a[0], batch_b[0], rtol=1e-12, atol=1e-15)  # vmap gives the same roads
    assert not np.allclose(batch_b[0], batch_b[1])
    left, right = batch_b[:, 0], batch_b[:, 1]
    pooled = np.sum(left * right) / np.sqrt(np.sum(left**2) * np.sum(right**2))
    assert abs(pooled) < 0.08


def test_vmapped_draws_are_the_single_key_draws():
    """Under vmap the normals are drawn key by key (road._normal): the same bits as one key at a time, for
    raw and typed keys, nested vmaps, and with the roughness differentiated through the batch."""
    kw = dict(length_m=20.0, ds_m=0.05)
    raw = jax.random.split(jax.random.PRNGKey(3), 6).reshape(2, 3, 2)
    nested = jax.jit(jax.vmap(jax.vmap(lambda k: road.iso8608_tracks(k, "C", **kw)[0])))(raw)
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(nested[i, j], road.iso8608_tracks(raw[i, j], "C", **kw)[0])
    typed = jax.vmap(lambda k: road.iso8608_tracks(k, "B", **kw)[1])(KEYS[:3])
    np.testing.assert_array_equal(typed[2], road.iso8608_tracks(KEYS[2], "B", **kw)[1])
    energy = lambda g: jnp.sum(jax.vmap(lambda k: road.iso8608_tracks(k, gd_n0_m3=g, **kw)[0])(KEYS[:3]) ** 2)
    assert jax.grad(energy)(64e-6) == pytest.approx(float(energy(64e-6)) / 64e-6, rel=1e-10)


def test_road_from_the_bins_with_power_is_the_full_draw_sum():
    """The generator makes only the normals of bins with power; the road is the one summed from the full
    draw (every bin's a_k, b_k from jax.random.normal(key, (2, 2, M/2 + 1)), the module docstring's sum
    written out as cosines and sines), to rounding, for a road whose band ends far below the Nyquist
    wavenumber."""
    kw = dict(length_m=60.0, ds_m=0.05, fade_m=0.0)
    n, m = road._grid(60.0, 0.05, N1, N2)
    key = KEYS[5]
    z = np.asarray(jax.random.normal(key, (2, 2, m // 2 + 1)))  # the draw of every bin
    nk = np.arange(m // 2 + 1) / (m * 0.05)
    lo, hi = np.clip(nk - 0.5 / (m * 0.05), N1, N2), np.clip(nk + 0.5 / (m * 0.05), N1, N2)
    amp = np.sqrt(road.ISO_CLASSES["B"] * road.N0_PER_M**2 * (1 / lo - 1 / hi))
    assert np.count_nonzero(amp) < m // 4  # most bins have no power
    j = np.arange(n)
    phase = 2 * np.pi * np.outer(np.arange(m // 2 + 1), j) / m
    # The two tracks are independent: track 0 reads (u + v) / sqrt 2, track 1 (u - v) / sqrt 2 of the two
    # complex normals u = z[0, 0] + i z[0, 1], v = z[1, 0] + i z[1, 1] (the surface's rho = 0 case).
    a = np.stack([z[0, 0] + z[1, 0], z[0, 0] - z[1, 0]]) / np.sqrt(2)
    b = np.stack([z[0, 1] + z[1, 1], z[0, 1] - z[1, 1]]) / np.sqrt(2)
    want = (amp * a) @ np.cos(phase) - (amp * b) @ np.sin(phase)
    h = np.asarray(jax.jit(lambda k: road.iso8608_tracks(k, "B", **kw)[0])(key))
    np.testing.assert_allclose(h, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_surface_variance_and_physical_coherence():
    h = _batch("B", surface=True, track_m=2.4)
    ratio = np.mean(h**2) / (np.pi / 2 * road.band_variance(64e-6))
    # The expected variance is exactly pi/2 sigma^2 (bin powers in closed form); 5 % is the sampling
    # spread of 64 low-frequency-dominated roads, not a grid error.
    assert ratio == pytest.approx(1.0, abs=0.05)
    expected_rho = _bessel_coherence(2.4)
    _, m = road._grid(LONG["length_m"], LONG["ds_m"], N1, N2)
    p, rho = road._bin_powers(m, LONG["ds_m"], N1, N2, True, 2.4)
    assert np.sum(p * rho) / np.sum(p) == pytest.approx(expected_rho, abs=1e-3)  # ny-quadrature error
    left, right = h[:, 0], h[:, 1]
    pooled = np.sum(left * right) / np.sqrt(np.sum(left**2) * np.sum(right**2))
    assert 0 < pooled < 1 and pooled == pytest.approx(expected_rho, abs=0.05)
    narrow = road._bin_powers(m, LONG["ds_m"], N1, N2, True, 0.5)
    assert np.sum(narrow[0] * narrow[1]) / np.sum(narrow[0]) > expected_rho  # closer lines, more coherent


def test_lead_in_fade_and_slopes():
    key, kw = KEYS[3], dict(length_m=20.0, ds_m=0.01, n_min_per_m=N1)
    h, dh = map(np.asarray, road.iso8608_tracks(key, "B", fade_m=5.0, **kw))
    h0, _ = map(np.asarray, road.iso8608_tracks(key, "B", fade_m=0.0, **kw))
    s = 0.01 * np.arange(h.shape[1])
    assert np.all(h[:, 0] == 0.0) and np.all(dh[:, 0] == 0.0)
    fade = np.where(s < 5.0, 0.5 * (1 - np.cos(np.pi * np.minimum(s, 5.0) / 5.0)), 1.0)
    np.testing.assert_allclose(h, h0 * fade, rtol=1e-12, atol=1e-15)
    central = (h[:, 2:] - h[:, :-2]) / 0.02  # fade derivative must be in dh
    assert np.max(np.abs(central - dh[:, 1:-1])) < 5e-3 * np.max(np.abs(dh))

    wheel = road.iso8608_road(key, "B", speed_mps=4.0, fade_m=5.0, **kw)
    for t in (-1.0, -1e-9, 0.0):
        y, ydot = road.evaluate(wheel, t, lags(3.0))
        assert np.all(np.asarray(y) == 0.0) and np.all(np.asarray(ydot) == 0.0)
    wb, v = 3.0, 4.0
    for t in np.linspace(0.1, 4.0, 17):
        y, yd = road.evaluate(wheel, t, lags(wb))
        yf, ydf = road.evaluate(wheel, t - wb / v, lags(wb))
        np.testing.assert_allclose(y[2:], yf[:2], rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(yd[2:], ydf[:2], rtol=1e-9, atol=1e-12)


def test_hermite_evaluate_against_direct_sum_and_derivatives():
    ds, v, wb, length = 0.05, 10.0, 3.5, 60.0
    key = KEYS[5]
    wheel = road.iso8608_road(key, "C", length_m=length, speed_mps=v, ds_m=ds, fade_m=0.0)
    _, m = road._grid(length, ds, N1, N2)
    spectra = jax.jit(road._spectra, static_argnums=(2, 3, 4, 5, 6, 7))  # one program, not one per operation
    x = np.asarray(spectra(key, jnp.asarray(64e-6 * 4), m, ds, N1, N2, False, 2.4))
    weights = np.full(m // 2 + 1, 2.0 / m)
    weights[[0, -1]] = 1.0 / m
    n_k = np.arange(m // 2 + 1) / (m * ds)

    def direct(s):  # dense sum of all bins, no FFT
        phase = np.exp(2j * np.pi * np.outer(s, n_k))
        return (phase * x[0] * weights).real.sum(1), (phase * x[0] * weights * 2j * np.pi * n_k).real.sum(1)

    ev = jax.jit(lambda w, t, wbase: road.evaluate(w, t, lags(wbase)))
    at = jax.jit(jax.vmap(lambda w, t, wbase: road.evaluate(w, t, lags(wbase)), in_axes=(None, 0, None)))
    nodes = np.array([0, 1, 17, 400, 1199])
    y_ref, dy_ref = direct(nodes * ds)
    got, got_dot = at(wheel, nodes * ds / v, wb)
    np.testing.assert_allclose(got[:, 0], y_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got_dot[:, 0], v * dy_ref, rtol=1e-9, atol=1e-12)
    mids = (np.arange(200, 1100, 7) + 0.37) * ds  # between nodes: cubic Hermite accuracy
    y_mid = np.asarray(at(wheel, mids / v, wb)[0][:, 0])
    y_ref_mid = direct(mids)[0]
    assert np.sqrt(np.mean((y_mid - y_ref_mid) ** 2)) < 1e-3 * np.sqrt(np.mean(y_ref_mid**2))
    for t in (0.8123, 2.2222, 4.0001):
        y, ydot = ev(wheel, t, wb)
        eps = 1e-6
        fd = (ev(wheel, t + eps, wb)[0] - ev(wheel, t - eps, wb)[0]) / (2 * eps)
        np.testing.assert_allclose(ydot, fd, rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(jax.jit(jax.jacfwd(lambda tt: ev(wheel, tt, wb)[0]))(t), ydot, rtol=1e-10, atol=1e-14)
        g = jax.grad(lambda tt: ev(wheel, tt, wb)[0][2])(t)
        assert g == pytest.approx(float(ydot[2]), rel=1e-10, abs=1e-14)
    # grad w.r.t. h, speed and wheelbase exists and is finite; vmap over time works
    loss = lambda w, wbase: jnp.sum(road.evaluate(w, 2.0, lags(wbase))[0] ** 2)
    gw, gwb = jax.grad(loss, argnums=(0, 1))(wheel, wb)
    assert np.all(np.isfinite(gw.h)) and np.isfinite(gw.speed) and np.isfinite(gwb) and float(gw.speed) != 0.0
    ys = jax.vmap(lambda tt: road.evaluate(wheel, tt, lags(wb))[0])(jnp.linspace(0.0, 5.0, 11))
    assert ys.shape == (11, 4)


def lags(wheelbase_m):
    """The distances behind the first line of the two-line vehicle's cylinders FL, FR, RL, RR."""
    return jnp.stack([0.0 * wheelbase_m, 0.0 * wheelbase_m, wheelbase_m, wheelbase_m])


def _lookup_numpy(wheel, t, wheelbase_m):
    """road.evaluate's reading written in NumPy from h and dh (no segment table): (4, B) y and ydot."""
    h, dh = np.asarray(wheel.h), np.asarray(wheel.dh)
    step, origin, speed = (np.asarray(a)[None, :] for a in (wheel.step, wheel.origin, wheel.speed))
    lag = np.array([0.0, 0.0, 1.0, 1.0])[:, None] if wheel.tracks is None else np.zeros((len(wheel.tracks), 1))
    u = (speed * t - lag * wheelbase_m - origin) / step
    n = h.shape[-1]
    k = np.clip(np.floor(u + 1e-7), 0, n - 2).astype(int)
    tau = u - k
    b = np.arange(h.shape[0])[None, :]
    rows = np.array((0, 1, 0, 1) if wheel.tracks is None else wheel.tracks)[:, None]
    h0, h1 = h[b, rows, k], h[b, rows, k + 1]
    if wheel.interp == "linear":
        y, dydu = h0 + tau * (h1 - h0), h1 - h0
    else:
        m0, m1 = dh[b, rows, k] * step, dh[b, rows, k + 1] * step
        y = (2 * tau**3 - 3 * tau**2 + 1) * h0 + (tau**3 - 2 * tau**2 + tau) * m0 + (3 * tau**2 - 2 * tau**3) * h1 \
            + (tau**3 - tau**2) * m1
        dydu = (6 * tau**2 - 6 * tau) * h0 + (3 * tau**2 - 4 * tau + 1) * m0 + (6 * tau - 6 * tau**2) * h1 \
            + (3 * tau**2 - 2 * tau) * m1
    inside = (u >= 0) & (u <= n - 1)
    return np.where(inside, y, 0.0), np.where(inside, speed * dydu / step, 0.0)


def test_batched_lookup_by_segment_rows_matches_numpy_and_each_input_alone():
    """A batch of inputs (one gathered row of the segment table per lookup) reads what a NumPy lookup of h and
    dh reads, and what each input reads alone; on knots, between them, before the start and past the end."""
    make = jax.vmap(lambda k, v: road.iso8608_road(k, "C", length_m=30.0, speed_mps=v, ds_m=0.05))
    wheels = make(KEYS[10:13], jnp.array([5.0, 10.0, 12.5]))
    lin = dataclasses.replace(wheels, interp="linear")
    times = np.array([-0.1, 0.0, 0.005, 0.09, 0.36, 1.0, 2.3456, 2.39, 6.0, 10.0])  # 0.09 s at 10 m/s: a knot
    for batch in (wheels, lin):
        table = road.segment_table(batch)
        assert table.shape == batch.h.shape[:2] + (batch.h.shape[-1] - 1, 2 if batch.interp == "linear" else 4)
        lookup = jax.jit(lambda w, t, tab: road.evaluate(w, t, lags(3.0), tab))
        for t in times:
            y, yd = lookup(batch, t, table)
            assert y.shape == (4, 3)
            y_np, yd_np = _lookup_numpy(batch, t, 3.0)
            np.testing.assert_allclose(y, y_np, rtol=1e-12, atol=1e-16)
            np.testing.assert_allclose(yd, yd_np, rtol=1e-12, atol=1e-14)
            for b in range(3):
                y1, yd1 = road.evaluate(jax.tree.map(lambda a: a[b], batch), t, lags(3.0))
                np.testing.assert_allclose(y[:, b], y1, rtol=1e-14, atol=1e-18)
                np.testing.assert_allclose(yd[:, b], yd1, rtol=1e-14, atol=1e-18)
    assert np.count_nonzero(lookup(wheels, 10.0, road.segment_table(wheels))[0]) == 0  # past every grid's end


def test_traced_roughness_and_speed():
    key = KEYS[1]
    kw = dict(length_m=60.0, ds_m=0.05)
    h1 = road.iso8608_tracks(key, gd_n0_m3=64e-6, **kw)[0]
    h4 = jax.jit(lambda g: road.iso8608_tracks(key, gd_n0_m3=g, **kw)[0])(4 * 64e-6)
    np.testing.assert_allclose(h4, 2 * h1, rtol=1e-12, atol=1e-15)
    energy = lambda g: jnp.sum(road.iso8608_tracks(key, gd_n0_m3=g, **kw)[0] ** 2)
    assert jax.grad(energy)(64e-6) == pytest.approx(float(energy(64e-6)) / 64e-6, rel=1e-10)
    batch = jax.jit(jax.vmap(lambda k, v: road.iso8608_road(k, "B", length_m=60.0, speed_mps=v)))
    wheels = batch(KEYS[:4], jnp.array([5.0, 10.0, 15.0, 20.0]))
    assert wheels.h.shape == (4, 2, 1201) and wheels.tracks is None


def test_corner_history_and_flat_road():
    dt = 0.01
    t = dt * np.arange(101)
    y = np.stack([np.sin(2 * np.pi * t), np.where(t >= 0.5, 0.02, 0.0), 0.01 * t, np.zeros_like(t)])
    ydot = np.stack([2 * np.pi * np.cos(2 * np.pi * t), np.zeros_like(t), np.full_like(t, 0.01), np.zeros_like(t)])
    wh = road.corner_history(y, dt, ydot)
    assert wh.interp == "hermite" and wh.tracks == (0, 1, 2, 3)
    yy, yd = road.evaluate(wh, 0.3333, lags(99.0))  # the wheelbase plays no role for histories
    assert yy[0] == pytest.approx(np.sin(2 * np.pi * 0.3333), abs=2e-7)
    assert yd[0] == pytest.approx(2 * np.pi * np.cos(2 * np.pi * 0.3333), rel=1e-4)
    assert yy[2] == pytest.approx(0.003333, rel=1e-9) and yd[2] == pytest.approx(0.01, rel=1e-9)
    lin = road.corner_history(y, dt)
    assert lin.interp == "linear"
    yy, yd = road.evaluate(lin, 0.495, lags(0.0))  # the step is ramped over one sample
    assert yy[1] == pytest.approx(0.01) and yd[1] == pytest.approx(2.0)
    for tt in (-0.01, 1.0001):
        assert np.all(np.asarray(road.evaluate(lin, tt, lags(0.0))[0]) == 0.0)
    with pytest.raises(ConfigError):
        road.corner_history(y[:3], dt)  # an odd number of wheels
    flat = road.flat_road()
    for tt in (-1.0, 0.0, 3.0):
        yy, yd = road.evaluate(flat, tt, lags(3.0))
        assert np.all(np.asarray(yy) == 0.0) and np.all(np.asarray(yd) == 0.0)
    assert road.road_length_m(10.0, 15.0) == pytest.approx(151.0)


def _write(tmp_path, text, name="p.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_round_trip(tmp_path):
    rows = [(0.0, 0.0, 1.0), (0.5, 10.0, -4.0), (1.5, 20.0, 6.0), (2.0, -5.0, 0.0), (3.5, 2.0, 2.0)]
    path = _write(tmp_path, "s_m,left_mm,right_mm\n" + "".join(f"{s},{l},{r}\n" for s, l, r in rows))
    v, wb = 2.0, 1.0
    wheel = road.profile_from_csv(path, v)
    assert wheel.interp == "linear" and float(wheel.step) <= 0.5
    s_rows, left, right = (np.array(c) for c in zip(*rows))
    for s in (0.0, 0.25, 0.5, 1.0, 1.9, 3.5, 2.7):
        y, ydot = road.evaluate(wheel, s / v, lags(wb))
        assert y[0] == pytest.approx(1e-3 * np.interp(s, s_rows, left), abs=1e-12)
        assert y[1] == pytest.approx(1e-3 * np.interp(s, s_rows, right), abs=1e-12)
        if s >= wb:
            assert y[3] == pytest.approx(1e-3 * np.interp(s - wb, s_rows, right), abs=1e-12)
    y, ydot = road.evaluate(wheel, 1.0 / v, lags(wb))  # inside the segment 0.5..1.5
    assert ydot[0] == pytest.approx(v * 1e-3 * (20.0 - 10.0) / 1.0)
    for s in (-0.1, 3.6, 100.0):
        y, ydot = road.evaluate(wheel, s / v, lags(wb))
        assert y[0] == 0.0 and y[1] == 0.0 and ydot[0] == 0.0
    arr = road.profile_from_arrays(s_rows, 1e-3 * left, 1e-3 * right, v)
    np.testing.assert_allclose(arr.h, wheel.h)


@pytest.mark.parametrize("text", [
    "s,left,right\n0,0,0\n1,0,0\n",              # wrong header
    "s_m,left_mm,right_mm\n0,0,0\n1,abc,0\n",    # non-numeric
    "s_m,left_mm,right_mm\n0,0,0\n1,nan,0\n",    # NaN
    "s_m,left_mm,right_mm\n0,0,0\n1,inf,0\n",    # infinite
    "s_m,left_mm,right_mm\n0,0,0\n2,1,1\n1,0,0\n",  # decreasing s
    "s_m,left_mm,right_mm\n0,0,0\n0,1,1\n",      # repeated s
    "s_m,left_mm,right_mm\n0,0,0\n1,0\n",        # missing column
    "s_m,left_mm,right_mm\n0,0,0\n",             # a single row
    "",                                          # empty file
])
def test_csv_malformed_raises(tmp_path, text):
    with pytest.raises(ConfigError) as err:
        road.profile_from_csv(_write(tmp_path, text), 10.0)
    assert "road.profile_csv" in str(err.value) and "\n" not in str(err.value)


def test_csv_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="road.profile_csv"):
        road.profile_from_csv(tmp_path / "nope.csv", 10.0)


def test_unknown_class_and_bad_band():
    with pytest.raises(ConfigError, match="road.class"):
        road.class_roughness("Z")
    with pytest.raises(ConfigError, match="road.class"):
        road.iso8608_tracks(KEYS[0], "Q", length_m=10.0)
    with pytest.raises(ConfigError, match="road.n_max_per_m"):
        road.iso8608_tracks(KEYS[0], "B", length_m=10.0, ds_m=0.5)  # Nyquist 1 /m < 2.83 /m
