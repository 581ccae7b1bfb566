"""IMU through the HTTP API: raw samples in, velocity and bias out, bad samples refused with the field named."""

from __future__ import annotations

import numpy as np

from tests.api.helpers import make_settings, open_client

G = 9.81
PARAMS = {"accel_noise_density": 2e-3, "gyro_noise_density": 1.7e-4, "accel_bias_random_walk": 3e-3,
          "gyro_bias_random_walk": 2e-5, "gravity": [0.0, 0.0, -G], "max_sample_gap_s": 0.05}


def _samples(t0: float, t1: float, accel_x: float) -> list[list[float]]:
    """A body accelerating along x at ``accel_x`` m/s², level, 100 Hz (the accelerometer also reads +g on z)."""
    return [[float(t), accel_x, 0.0, G, 0.0, 0.0, 0.0] for t in np.arange(t0, t1 + 1e-9, 0.01)]


def _imu(a: str, b: str, t0: float, t1: float, **extra) -> dict:
    return {"type": "imu", "from": a, "to": b, "from_stamp": t0, "to_stamp": t1,
            "samples": _samples(t0, t1, 1.0), **extra}


def test_imu_keyframes_get_velocity_and_bias_in_the_trajectory(tmp_path):
    prior = {"type": "prior", "key": "m/0", "stamp": 0.0, "pose": {"t": [0, 0, 0], "q_wxyz": [1, 0, 0, 0]},
             "sigmas": [1e-3] * 6}
    first = _imu("m/0", "m/1", 0.0, 0.5, params=PARAMS, from_velocity=[0.0, 0.0, 0.0], from_velocity_sigma=0.01)
    with open_client(make_settings(tmp_path)) as client:
        reply = client.post("/v1/sessions/default/factors", json={"factors": [prior, first]})
        assert reply.status_code == 200, reply.text
        reply = client.post("/v1/sessions/default/factors", json={"factors": [_imu("m/1", "m/2", 0.5, 1.0)]})
        assert reply.status_code == 200, reply.text
        columns = client.get("/v1/sessions/default/trajectory", params={"robot": "m"}).json()["robots"]["m"]
    assert columns["indices"] == [0, 1, 2]
    # x = a t² / 2 and v = a t for a = 1 m/s² from rest: the IMU prediction is all the information there is.
    np.testing.assert_allclose(np.array(columns["t"])[:, 0], [0.0, 0.125, 0.5], atol=2e-3)
    np.testing.assert_allclose(np.array(columns["velocity"])[:, 0], [0.0, 0.5, 1.0], atol=5e-3)
    assert len(columns["bias"]) == 3 and all(len(row) == 6 for row in columns["bias"])


def test_imu_samples_out_of_order_are_refused_and_change_nothing(tmp_path):
    prior = {"type": "prior", "key": "m/0", "stamp": 0.0, "pose": {"t": [0, 0, 0], "q_wxyz": [1, 0, 0, 0]},
             "sigmas": [1e-3] * 6}
    bad = _imu("m/0", "m/1", 0.0, 0.5, params=PARAMS)
    bad["samples"][3], bad["samples"][4] = bad["samples"][4], bad["samples"][3]
    with open_client(make_settings(tmp_path)) as client:
        reply = client.post("/v1/sessions/default/factors", json={"factors": [prior, bad]})
        assert reply.status_code == 422
        assert "samples" in reply.json()["error"]["field"]
        assert client.get("/v1/sessions/default").json()["poses"] == 0
