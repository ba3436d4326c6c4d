"""Past LiDAR sweeps on the real-calibration table set, and the devkit's multisweep math to check them.

:func:`add_sweeps` extends a :func:`tests.data.nuscenes_table_builder.build_tables` set (the real
demo frame's calibration and ego pose) with the devkit layout of non-keyframe sweeps: files
``sweeps/LIDAR_TOP/*.pcd.bin`` and ``sample_data`` rows with ``is_key_frame = false`` chained by
``prev`` / ``next`` between the previous keyframe and the current one. Each sweep has its own ego
pose (the ego drove towards the keyframe pose) and the last one its own calibration.

:func:`devkit_multisweep` is a straightforward transcription of nuscenes-devkit 1.2.0's
``LidarPointCloud.from_file_multisweep`` (a loop with 4x4 matrices, pyquaternion's rotation
matrix), written against the JSON tables, so the adapters are checked against it and not
against themselves.
"""

from __future__ import annotations

import json
from functools import reduce
from pathlib import Path

import numpy as np

from tests.data.nuscenes_table_builder import BuiltTables, read_table, token, write_tables

#: sweeps between the previous keyframe and the current one, newest first, microseconds before it.
SWEEP_OFFSETS_US = (50_212, 99_874, 150_031)


def _quaternion(angle: float, axis: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def add_sweeps(built: BuiltTables, seed: int = 0) -> list[str]:
    """Add the sweeps of :data:`SWEEP_OFFSETS_US` before the current keyframe; returns their
    ``sample_data`` tokens, newest first. Sweep points: a shuffled subset of the keyframe's, jittered,
    plus points inside the 1 m square around the sensor (which ``remove_close`` must take out)."""
    rng = np.random.default_rng(seed)
    table_dir = built.table_dir
    sample_data = read_table(table_dir, "sample_data")
    calibs = read_table(table_dir, "calibrated_sensor")
    egos = read_table(table_dir, "ego_pose")
    lidar = {sd["sample_token"]: sd for sd in sample_data if sd["filename"].startswith("samples/LIDAR_TOP/")}
    prev_key, key = lidar[built.samples[0]], lidar[built.samples[1]]
    key_ego = next(e for e in egos if e["token"] == key["ego_pose_token"])
    key_calib = next(c for c in calibs if c["token"] == key["calibrated_sensor_token"])
    key_points = np.fromfile(built.root / key["filename"], dtype=np.float32).reshape(-1, 5)
    heading = np.array(key_ego["rotation"])
    stem = Path(key["filename"]).name.split("__")[0]
    new = []
    for k, offset in enumerate(SWEEP_OFFSETS_US):
        stamp = key["timestamp"] - offset
        ego_tok, sd_tok = token("sweep-ego", k), token("sweep-sd", k)
        forward = np.array([np.cos(0.4), np.sin(0.4), 0.0])
        egos.append({"token": ego_tok, "timestamp": stamp,
                     "translation": (np.array(key_ego["translation"]) - 8.0 * 1e-6 * offset * forward
                                     + [0.0, 0.0, 0.01 * k]).tolist(),
                     "rotation": _quat_mul(heading, _quaternion(-0.02 * (k + 1), [0.05, -0.03, 1.0])).tolist()})
        calib_tok = key_calib["token"]
        if k == len(SWEEP_OFFSETS_US) - 1:  # its own calibration, e.g. after a re-calibration
            calib_tok = token("sweep-calib", k)
            calibs.append({**key_calib, "token": calib_tok,
                           "translation": (np.array(key_calib["translation"]) + [0.02, -0.01, 0.03]).tolist(),
                           "rotation": _quat_mul(np.array(key_calib["rotation"]),
                                                 _quaternion(0.004, [1.0, 0.5, 0.2])).tolist()})
        pick = rng.permutation(key_points.shape[0])[: key_points.shape[0] // 2]
        pts = key_points[pick].copy()
        pts[:, :3] += rng.normal(0.0, 0.05, (pts.shape[0], 3)).astype(np.float32)
        close = np.zeros((40, 5), dtype=np.float32)
        close[:, :2] = rng.uniform(-0.99, 0.99, (40, 2))
        close[:, 2] = rng.uniform(-1.5, 0.5, 40)
        close[:, 3] = rng.uniform(0, 255, 40)
        filename = f"sweeps/LIDAR_TOP/{stem}__LIDAR_TOP__{stamp}.pcd.bin"
        (built.root / filename).parent.mkdir(parents=True, exist_ok=True)
        np.concatenate([pts, close]).astype(np.float32).tofile(built.root / filename)
        new.append({**key, "token": sd_tok, "ego_pose_token": ego_tok, "calibrated_sensor_token": calib_tok,
                    "timestamp": stamp, "is_key_frame": False, "filename": filename, "prev": "", "next": ""})
    chain = [prev_key, *reversed(new), key]  # oldest first
    for older, newer in zip(chain, chain[1:]):
        older["next"], newer["prev"] = newer["token"], older["token"]
    write_tables(table_dir, {"sample_data": sample_data + new, "calibrated_sensor": calibs, "ego_pose": egos})
    return [sd["token"] for sd in new]


# --------------------------------------------------------------------------- the devkit's math
def _rotation_matrix(q: list[float]) -> np.ndarray:
    """pyquaternion's ``Quaternion(q).rotation_matrix`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _transform_matrix(translation: list[float], rotation: list[float], inverse: bool = False) -> np.ndarray:
    """``nuscenes.utils.geometry_utils.transform_matrix``."""
    tm = np.eye(4)
    if inverse:
        rot_inv = _rotation_matrix(rotation).T
        tm[:3, :3] = rot_inv
        tm[:3, 3] = rot_inv.dot(np.transpose(-np.array(translation)))
    else:
        tm[:3, :3] = _rotation_matrix(rotation)
        tm[:3, 3] = np.transpose(np.array(translation))
    return tm


def devkit_multisweep(root: Path, version: str, sample_token: str, nsweeps: int,
                      min_distance: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``LidarPointCloud.from_file_multisweep(nusc, sample, 'LIDAR_TOP', 'LIDAR_TOP', nsweeps)``:
    ``(points (4, P) float32 x, y, z, intensity, times (1, P) float64)``."""
    tables = {name: {r["token"]: r for r in json.loads((root / version / f"{name}.json").read_text())}
              for name in ("sample_data", "ego_pose", "calibrated_sensor")}
    sample_data, ego_pose, calibrated_sensor = tables["sample_data"], tables["ego_pose"], tables["calibrated_sensor"]
    ref_sd_rec = next(sd for sd in sample_data.values() if sd["sample_token"] == sample_token and sd["is_key_frame"]
                      and sd["filename"].startswith("samples/LIDAR_TOP/"))
    points = np.zeros((4, 0), dtype=np.float32)
    all_times = np.zeros((1, 0))
    ref_pose_rec = ego_pose[ref_sd_rec["ego_pose_token"]]
    ref_cs_rec = calibrated_sensor[ref_sd_rec["calibrated_sensor_token"]]
    ref_time = 1e-6 * ref_sd_rec["timestamp"]
    ref_from_car = _transform_matrix(ref_cs_rec["translation"], ref_cs_rec["rotation"], inverse=True)
    car_from_global = _transform_matrix(ref_pose_rec["translation"], ref_pose_rec["rotation"], inverse=True)
    current_sd_rec = ref_sd_rec
    for _ in range(nsweeps):
        scan = np.fromfile(root / current_sd_rec["filename"], dtype=np.float32)
        pc = scan.reshape((-1, 5))[:, :4].T
        x_filt = np.abs(pc[0, :]) < min_distance
        y_filt = np.abs(pc[1, :]) < min_distance
        pc = pc[:, np.logical_not(np.logical_and(x_filt, y_filt))]
        current_pose_rec = ego_pose[current_sd_rec["ego_pose_token"]]
        global_from_car = _transform_matrix(current_pose_rec["translation"], current_pose_rec["rotation"])
        current_cs_rec = calibrated_sensor[current_sd_rec["calibrated_sensor_token"]]
        car_from_current = _transform_matrix(current_cs_rec["translation"], current_cs_rec["rotation"])
        trans_matrix = reduce(np.dot, [ref_from_car, car_from_global, global_from_car, car_from_current])
        pc[:3, :] = trans_matrix.dot(np.vstack((pc[:3, :], np.ones(pc.shape[1]))))[:3, :]
        time_lag = ref_time - 1e-6 * current_sd_rec["timestamp"]
        all_times = np.hstack((all_times, time_lag * np.ones((1, pc.shape[1]))))
        points = np.hstack((points, pc))
        if current_sd_rec["prev"] == "":
            break
        current_sd_rec = sample_data[current_sd_rec["prev"]]
    return points, all_times


# --------------------------------------------------------------------------- mmdetection3d infos
def _pose(tables: dict[str, dict], sd: dict, name: str) -> np.ndarray:
    rec = tables[name][sd["ego_pose_token" if name == "ego_pose" else "calibrated_sensor_token"]]
    return _transform_matrix(rec["translation"], rec["rotation"])


def write_swept_info(built: BuiltTables, info_dir: Path, form: str, nsweeps: int = 10) -> Path:
    """``<built.root>/swept.pkl``: the demo info of ``info_dir`` with the keyframe's poses taken from
    the tables and its past sweeps (the ``prev`` chain, at most ``nsweeps - 1``) in ``form``: "v2"
    (``lidar_sweeps`` with ``lidar2ego`` + ``ego2global``), "v2-lidar2sensor" (``lidar_sweeps`` with
    ``lidar2sensor`` only) or "v1" (``sweeps`` with ``sensor2lidar_rotation`` / ``_translation``)."""
    import pickle

    tables = {name: {r["token"]: r for r in read_table(built.table_dir, name)}
              for name in ("sample_data", "ego_pose", "calibrated_sensor")}
    key = next(sd for sd in tables["sample_data"].values() if sd["sample_token"] == built.samples[1]
               and sd["is_key_frame"] and sd["filename"].startswith("samples/LIDAR_TOP/"))
    key_l2e, key_e2g = _pose(tables, key, "calibrated_sensor"), _pose(tables, key, "ego_pose")
    info = pickle.loads(next(info_dir.glob("*.pkl")).read_bytes())
    entry = info["data_list"][0]
    entry["ego2global"] = key_e2g.tolist()
    entry["lidar_points"]["lidar2ego"] = key_l2e.tolist()
    entry["timestamp"] = key["timestamp"] / 1e6
    sweeps, sd = [], key
    while len(sweeps) < nsweeps - 1 and sd["prev"]:
        sd = tables["sample_data"][sd["prev"]]
        l2e, e2g = _pose(tables, sd, "calibrated_sensor"), _pose(tables, sd, "ego_pose")
        sensor2lidar = reduce(np.dot, [np.linalg.inv(key_l2e), np.linalg.inv(key_e2g), e2g, l2e])
        if form == "v1":
            sweeps.append({"data_path": f"./data/nuscenes/{sd['filename']}", "timestamp": sd["timestamp"],
                           "sensor2lidar_rotation": sensor2lidar[:3, :3], "sensor2lidar_translation": sensor2lidar[:3, 3]})
            continue
        points = {"lidar_path": sd["filename"]}
        if form == "v2":
            points["lidar2ego"], extra = l2e.tolist(), {"ego2global": e2g.tolist()}
        else:
            points["lidar2sensor"], extra = np.linalg.inv(sensor2lidar).tolist(), {}
        sweeps.append({"lidar_points": points, "timestamp": sd["timestamp"] / 1e6, **extra})
    entry["sweeps" if form == "v1" else "lidar_sweeps"] = sweeps
    path = built.root / "swept.pkl"
    path.write_bytes(pickle.dumps(info))
    return path
