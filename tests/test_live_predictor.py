"""Live forecasters: one pose at a time gives what the offline predictor gives over the session."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labpipe.bundle import Bundle
from labpipe.demo import sample_path
from labpipe.errors import LabpipeError
from labpipe.io.registry import read
from labpipe.live.predictor import KalmanForecaster, ModelForecaster, ObservedForecaster, Ring
from labpipe.models import build_model
from labpipe.models.baselines import KalmanCA
from labpipe.predict import encode_session
from labpipe.skeleton import load_skeleton


def tiny_bundle(kind: str, species: str = "mouse", t_in: int = 12, yaw_reference: int | None = None,
                model_kind: str = "hmr") -> Bundle:
    """A small untrained bundle; output weights scaled up so that forecasts differ from the last pose.

    ``yaw_reference`` None leaves it out of ``features`` (a bundle written before
    it existed: canonical yaw relative to frame -1).
    """
    skel = load_skeleton(f"liex-{species}")
    per = 3 if kind == "liex_lie" else 2
    torch.manual_seed(0)
    model = build_model(model_kind, input_size=per * (skel.n_joints - 1), hidden_size=8)
    features = {"kind": kind, "species": species} | ({} if yaw_reference is None else {"yaw_reference": yaw_reference})
    return Bundle(kind=model_kind, model_config=model.config, features=features,
                  skeleton_toml=skel.to_toml(), experiment={"windows": {"input": t_in}}, fps=25.0,
                  state_dict=model.state_dict())


@pytest.fixture(scope="module")
def mouse():
    return read(sample_path("liex_mouse_S2.txt"), format="liex", skeleton="liex-mouse")


@pytest.fixture(scope="module")
def fish():
    return read(sample_path("liex_fish_S6_first600.txt"), format="liex", skeleton="liex-fish")


def test_ring_window_is_last_rows_in_order():
    r = Ring(3, (2,))
    for k in range(7):
        r.push(np.array([k, -k]))
    np.testing.assert_array_equal(r.window()[:, 0], [4, 5, 6])
    np.testing.assert_array_equal(r.last(2)[:, 0], [5, 6])
    assert r.full and r.count == 7


@pytest.mark.parametrize("kind,ref", [("liex_transport", None), ("liex_lie", None), ("liex_canonical", None),
                                      ("liex_canonical", -2)])
@pytest.mark.parametrize("species", ["mouse", "fish"])
@pytest.mark.parametrize("prepare", [False, True])
def test_streaming_features_and_forecasts_equal_offline(kind, ref, species, prepare, mouse, fish):
    """Frame by frame, with or without the encoder run ahead (prepare), as the network on the offline window."""
    session = mouse if species == "mouse" else fish
    bundle = tiny_bundle(kind, species, yaw_reference=ref)
    feats, ctx = encode_session(bundle, session, "s")  # (T, I, F), the offline path
    if kind == "liex_canonical":
        feats[..., 0] = ctx["yaw"]
    live = ModelForecaster(bundle, session.skeleton, horizon_ms=200)
    assert live.can_prepare == (kind != "liex_canonical" or ref == -2)
    model = bundle.build()
    for t in range(150):
        live.push(session.keypoints[t])
        got = live.feats.last()[0].astype(np.float64)
        if kind == "liex_canonical":
            got[:, 0] = live.codec.yaw.last()[0]
        np.testing.assert_allclose(got, feats[t], atol=2e-5)
        fc = live.forecast()
        if t < 11:
            assert fc is None
            continue
        win = feats[t - 11 : t + 1].copy()
        if kind == "liex_canonical":
            k = -1 if ref is None else ref
            win[..., 0] -= win[k, :, 0]
        with torch.no_grad():
            want = model(torch.from_numpy(np.ascontiguousarray(win.swapaxes(0, 1)).astype(np.float32)), 5).numpy()
        np.testing.assert_allclose(live.last_features, want.swapaxes(0, 1), atol=1e-4)
        assert fc.shape == (5, 1, session.n_joints, 3) and np.isfinite(fc).all()
        if prepare:
            live.prepare()
            assert (live._prepared is not None) == live.can_prepare


@pytest.mark.parametrize("kind,ref", [("liex_transport", None), ("liex_lie", None), ("liex_canonical", None),
                                      ("liex_canonical", -2)])
def test_streaming_positions_equal_offline_decode(kind, ref, fish):
    """Positions too, once both use the same bone lengths (live: the window's median)."""
    from labpipe.predict import decode

    bundle = tiny_bundle(kind, "fish", yaw_reference=ref)
    feats, ctx = encode_session(bundle, fish, "s")
    live = ModelForecaster(bundle, fish.skeleton, horizon_ms=200)
    for t in range(60):
        live.push(fish.keypoints[t])
    fc = live.forecast()
    pos = ctx["positions"][48:60]  # the window the live lengths come from
    ctx["positions"] = np.concatenate([pos] * 5)  # same median, and decode reads the last root from [last]
    last = np.array([len(ctx["positions"]) - 1])
    if kind == "liex_canonical":
        ctx["yaw"] = np.concatenate([ctx["yaw"][48:60]] * 5)
    ref = decode(bundle, live.last_features[None].astype(np.float64), ctx, last, fish)[0]
    np.testing.assert_allclose(fc, ref, atol=1e-6)


def test_decoded_forecast_keeps_bone_lengths_and_root(mouse):
    bundle = tiny_bundle("liex_transport")
    live = ModelForecaster(bundle, mouse.skeleton, horizon_ms=400)
    for t in range(30):
        live.push(mouse.keypoints[t])
    fc = live.forecast()  # (10, 1, J, 3)
    bones = np.linalg.norm(np.diff(fc, axis=2), axis=-1)  # chain: bone k joins joints k and k+1
    observed = np.linalg.norm(np.diff(mouse.keypoints[18:30], axis=2), axis=-1)
    np.testing.assert_allclose(bones, np.broadcast_to(np.median(observed, axis=0), bones.shape), rtol=1e-9)
    np.testing.assert_allclose(fc[:, 0, 0], np.broadcast_to(mouse.keypoints[29, 0, 0], (10, 3)))


def test_missing_joint_withholds_forecast_for_a_window(mouse):
    live = ModelForecaster(tiny_bundle("liex_transport"), mouse.skeleton, horizon_ms=200)
    for t in range(20):
        live.push(mouse.keypoints[t])
    assert live.forecast() is not None
    pose = mouse.keypoints[20].copy()
    pose[0, 3] = np.nan
    live.push(pose)
    for t in range(21, 32):  # 11 complete frames: the 12-frame window still holds the gap
        assert live.forecast() is None
        live.push(mouse.keypoints[t])
    assert live.forecast() is None
    live.push(mouse.keypoints[32])
    assert live.forecast() is not None


def test_other_skeleton_and_h36m_models_refused(mouse, fish):
    with pytest.raises(LabpipeError, match="not the one the model was trained on"):
        ModelForecaster(tiny_bundle("liex_transport", "mouse"), fish.skeleton, 200)
    b = tiny_bundle("liex_transport")
    b.features = {"kind": "h36m_expmap"}
    with pytest.raises(LabpipeError, match="exponential maps"):
        ModelForecaster(b, mouse.skeleton, 200)


def test_kalman_forecaster_equals_kalmanca_on_the_window(mouse):
    live = KalmanForecaster(fps=25.0, horizon_ms=200, window=20, process_noise=1e-2, measurement_noise=1.0)
    for t in range(25):
        live.push(mouse.keypoints[t])
    fc = live.forecast()
    win = mouse.keypoints[5:25].reshape(1, 20, -1)
    ref = KalmanCA(win.shape[-1], process_noise=1e-2, measurement_noise=1.0)(torch.from_numpy(win), 5).numpy()
    np.testing.assert_allclose(fc.reshape(5, -1), ref[0], rtol=1e-9, atol=1e-9)


def test_observed_forecaster_repeats_the_pose(mouse):
    live = ObservedForecaster(25.0, 120)
    assert live.forecast() is None
    live.push(mouse.keypoints[3])
    fc = live.forecast()
    assert fc.shape == (3,) + mouse.keypoints[3].shape
    np.testing.assert_array_equal(fc[2], mouse.keypoints[3])


@pytest.mark.parametrize("window", [1, 3])
def test_hmr_cached_frame_terms_give_the_same_forecast(window):
    torch.manual_seed(1)
    model = build_model("hmr", input_size=6, hidden_size=12, context_window=window).eval()
    x = torch.randn(2, 15, 6)
    with torch.no_grad():
        ref = model(x, 6)
        terms = torch.cat([model.frame_terms(x[:, k : k + 1]) for k in range(14)], dim=1)  # one frame at a time
        got = model.forward_terms(terms, x[:, -1], 6)
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)
    with pytest.raises(RuntimeError, match="eval"):
        model.train().frame_terms(x)


def test_live_kalman_is_the_offline_scorings_kalman(mouse):
    from labpipe.live.score import kalman_forecast

    offline, horizon_s = kalman_forecast(mouse.keypoints[:40], 25.0, 0.2)
    live = KalmanForecaster(fps=25.0, horizon_ms=200)
    for t in range(40):
        live.push(mouse.keypoints[t])
        fc = live.forecast()
        if fc is not None:
            np.testing.assert_allclose(fc, offline[t], rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(live.horizon_s, horizon_s)


@pytest.mark.parametrize("ref", [None, -2])
def test_live_forecast_equals_predict_session(ref, fish):
    """The live model output is the offline prediction's for the same window (canonical, both references).

    (Positions differ by the bone lengths: live, the window's median; offline, the session's.)
    """
    from labpipe.predict import predict_session

    bundle = tiny_bundle("liex_canonical", "fish", yaw_reference=ref)
    pred = predict_session(bundle, fish, 200.0, "s")
    live = ModelForecaster(bundle, fish.skeleton, horizon_ms=200)
    for t in range(40):
        live.push(fish.keypoints[t])
        live.prepare()
    assert live.forecast() is not None  # window frames 28..39: offline row 39 - 11
    np.testing.assert_allclose(live.last_features, pred.features[28], atol=1e-4)


def test_prepared_encoder_is_used_once_and_only_for_the_next_pose(mouse, monkeypatch):
    live = ModelForecaster(tiny_bundle("liex_canonical", "mouse", yaw_reference=-2), mouse.skeleton, horizon_ms=200)
    calls = []
    real = live._encode
    monkeypatch.setattr(live, "_encode", lambda *a: calls.append(1) or real(*a))
    for t in range(12):
        live.push(mouse.keypoints[t])
    live.forecast()
    assert len(calls) == 1  # nothing prepared: the encoder runs in forecast
    live.prepare()
    live.push(mouse.keypoints[12])
    live.forecast()
    assert len(calls) == 2  # prepared ahead, not run again
    live.prepare()
    live.push(mouse.keypoints[13])
    live.push(mouse.keypoints[14])  # two poses since prepare: the prepared state is stale
    fresh = ModelForecaster(tiny_bundle("liex_canonical", "mouse", yaw_reference=-2), mouse.skeleton, horizon_ms=200)
    for t in range(15):
        fresh.push(mouse.keypoints[t])
    np.testing.assert_allclose(live.forecast(), fresh.forecast(), atol=1e-9)
    assert len(calls) == 4


@pytest.mark.parametrize("cfg", [{}, {"decoder_layers": 1}, {"decoder_layers": 3, "hidden_size": 20}])
def test_numpy_decoder_equals_torch_decoder(cfg):
    from labpipe.models.hmr_numpy import HMRDecoderNumpy

    torch.manual_seed(3)
    model = build_model("hmr", input_size=7, **({"hidden_size": 16} | cfg)).eval()
    for p in model.parameters():
        torch.nn.init.normal_(p, 0.0, 0.3)  # larger than the initial weights: every term matters
    x = torch.randn(3, 20, 7)
    with torch.no_grad():
        states = model.encode(x[:, :-1])
        want = model._decode(*states, x[:, -1], 9).numpy()
    got = HMRDecoderNumpy(model)(*(s.numpy() for s in states), x[:, -1].numpy(), 9)
    assert got.dtype == np.float32 and got.shape == (3, 9, 7)
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-5)


def test_a_missing_first_bone_interrupts_the_yaw_only_for_a_window(mouse):
    """One frame without a heading used to make every later canonical yaw NaN, live and offline."""
    from labpipe.predict import predict_session
    from labpipe.protocols.liex import unwrap_yaw
    from labpipe.session import Session

    rng = np.random.default_rng(0)
    psi = np.cumsum(rng.normal(0, 0.8, size=60))
    wrapped = np.angle(np.exp(1j * psi))
    np.testing.assert_allclose(unwrap_yaw(wrapped), np.unwrap(wrapped))
    gappy = wrapped.copy()
    gappy[[0, 10, 11, 30]] = np.nan
    got = unwrap_yaw(gappy)
    assert np.isnan(got[[0, 10, 11, 30]]).all() and np.isfinite(np.delete(got, [0, 10, 11, 30])).all()
    # each finite step is the shorter way round from the last finite yaw
    fin = np.flatnonzero(np.isfinite(gappy))
    steps = np.diff(got[fin])
    assert (np.abs(steps) <= np.pi + 1e-12).all()
    np.testing.assert_allclose(np.angle(np.exp(1j * got[fin])), gappy[fin], atol=1e-12)

    kp = mouse.keypoints[:80].copy()
    kp[20, 0, 1] = np.nan  # the first bone's far joint: no heading in frame 20
    session = Session(keypoints=kp, skeleton=mouse.skeleton, fps=mouse.fps, units=mouse.units)
    bundle = tiny_bundle("liex_canonical", "mouse", yaw_reference=-2)
    pred = predict_session(bundle, session, 200.0, "s")
    live = ModelForecaster(bundle, mouse.skeleton, horizon_ms=200)
    for t in range(80):
        live.push(kp[t])
        fc = live.forecast()
        if t < 32:  # 12 complete frames are needed after frame 20
            assert fc is None or t < 20
            continue
        assert np.isfinite(fc).all()
        np.testing.assert_allclose(live.last_features, pred.features[t - 11], atol=1e-4)
        live.prepare()


def test_live_ensemble_forecast_equals_predict_session(fish):
    """An ensemble bundle runs live through the generic torch path and forecasts what predict writes offline."""
    from labpipe.ensemble import ensemble_bundle
    from labpipe.predict import predict_session

    members = [tiny_bundle("liex_canonical", "fish", yaw_reference=-2, model_kind=k) for k in ("hmr", "res_gru")]
    bundle = ensemble_bundle(members, ["hmr", "res_gru"])
    pred = predict_session(bundle, fish, 200.0, "s")
    live = ModelForecaster(bundle, fish.skeleton, horizon_ms=200)
    assert not live.cache_terms  # no per-frame HMR terms for an ensemble: the whole window goes through torch
    for t in range(40):
        live.push(fish.keypoints[t])
        live.prepare()
    assert live.forecast() is not None
    np.testing.assert_allclose(live.last_features, pred.features[28], atol=1e-4)
