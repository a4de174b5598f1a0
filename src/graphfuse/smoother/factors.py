"""The factors of the rover graph, built in plain sight (keys X(k) pose, V(k) velocity, B(k) IMU bias).

- CombinedImuFactor(X(k-1), V(k-1), X(k), V(k), B(k-1), B(k)) from GTSAM's own preintegration, with the
  IMU mount from the static TF as body_P_sensor;
- a wheel BetweenFactorPose3(X(k-1), X(k)) from the integrated wheel twist; its (yaw, x, y) covariance is
  propagated from the message covariances;
- the planar-motion constraint of a ground rover, carried by the same between factor: between consecutive
  keyframes relative roll, pitch and z are zero to within `planar.roll_pitch_sigma` / `planar.z_sigma`.
  When the wheels are missing a between factor carrying only that constraint is added;
- while the IMU is missing: a weak velocity random walk BetweenFactorVector(V(k-1), V(k)) and the bias
  random walk BetweenFactorConstantBias, so that V and B stay determined (no "Indeterminate linear system");
- priors on X(0), V(0), B(0);
- scan-match BetweenFactorPose3(X(k-N), X(k)) from 2D ICP (graphfuse.scanmatch): (yaw, x, y) from the ICP
  covariance (degenerate directions already inflated there), roll/pitch/z left free (sigma SCAN_FREE; the wheel factor carries
  the planar constraint);
- loop-closure BetweenFactorPose3(X(j), X(k)) from a verified ICP match, with a Cauchy kernel: a wrong
  closure that slips through verification is down-weighted, and removed after the update if it still
  disagrees (estimator.py). It carries (yaw, x, y) only. Beside it, a Gaussian "same floor" factor on
  relative roll, pitch, z: the planar-rover constraint the wheel factor applies to consecutive keyframes,
  applied to the revisit; it holds whether or not the scan association is right, so it is not robustified.
Pose3 tangent order is [roll, pitch, yaw, x, y, z] (rotation first), see ../shared/notes/gtsam-4.3.md.
"""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

LOOSE = 1e3     # sigma for "not constrained" directions of a between factor
SCAN_FREE = 1.0  # sigma of roll, pitch, z in scan-match factors (the wheel factor carries the planar constraint)


def imu_params(imu, cfg: dict) -> gtsam.PreintegrationCombinedParams:
    c = cfg["imu"]
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(c["gravity"])
    p.setGyroscopeCovariance(np.eye(3) * imu.gyro_density ** 2)
    p.setAccelerometerCovariance(np.eye(3) * imu.acc_density ** 2)
    p.setIntegrationCovariance(np.eye(3) * c["integration_sigma"] ** 2)
    p.setBiasOmegaCovariance(np.eye(3) * c["gyro_bias_random_walk"] ** 2)
    p.setBiasAccCovariance(np.eye(3) * c["accel_bias_random_walk"] ** 2)
    p.setBodyPSensor(gtsam.Pose3(imu.body_T_imu))
    return p


def priors(cfg: dict, v0_world: np.ndarray) -> gtsam.NonlinearFactorGraph:
    pr, ic = cfg["prior"], cfg["imu"]
    g = gtsam.NonlinearFactorGraph()
    rp, yaw, pos = pr["roll_pitch_sigma"], pr["yaw_sigma"], pr["position_sigma"]
    g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(),
                                 gtsam.noiseModel.Diagonal.Sigmas(np.array([rp, rp, yaw, pos, pos, pos]))))
    g.add(gtsam.PriorFactorVector(V(0), v0_world, gtsam.noiseModel.Isotropic.Sigma(3, pr["velocity_sigma"])))
    g.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(
        np.array([ic["initial_accel_bias_sigma"]] * 3 + [ic["initial_gyro_bias_sigma"]] * 3))))
    return g


def wheel_covariance6(delta: np.ndarray, P: np.ndarray, cfg: dict) -> np.ndarray:
    """6x6 covariance in Pose3 tangent order of the wheel between factor (planar terms included).

    P is over (dx, dy, dth) in the frame of X(k-1); Pose3's local translation error lives in the frame of
    the measured relative pose, so the xy block is rotated by -dth."""
    w, pl = cfg["wheel"], cfg["planar"]
    c, s = np.cos(delta[2]), np.sin(delta[2])
    J = np.array([[0.0, 0.0, 1.0], [c, s, 0.0], [-s, c, 0.0]])   # (yaw, x', y') <- (dx, dy, dth)
    Pyxy = J @ P @ J.T
    Pyxy[0, 0] = max(Pyxy[0, 0], w["min_sigma_yaw"] ** 2)
    Pyxy[1, 1] = max(Pyxy[1, 1], w["min_sigma_xy"] ** 2)
    Pyxy[2, 2] = max(Pyxy[2, 2], w["min_sigma_xy"] ** 2)
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = pl["roll_pitch_sigma"] ** 2
    cov[5, 5] = pl["z_sigma"] ** 2
    cov[2:5, 2:5] = Pyxy
    return cov


def wheel_factor(k: int, delta: np.ndarray, cov6: np.ndarray, cfg: dict) -> gtsam.BetweenFactorPose3:
    noise = gtsam.noiseModel.Gaussian.Covariance(cov6)
    w = cfg["wheel"]
    if w["robust"] == "huber":
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(w["robust_k"]), noise)
    elif w["robust"] == "cauchy":
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(w["robust_k"]), noise)
    measured = gtsam.Pose3(gtsam.Rot3.Yaw(float(delta[2])), gtsam.Point3(float(delta[0]), float(delta[1]), 0.0))
    return gtsam.BetweenFactorPose3(X(k - 1), X(k), measured, noise)


def planar_only_factor(k: int, cfg: dict) -> gtsam.BetweenFactorPose3:
    pl = cfg["planar"]
    sig = np.array([pl["roll_pitch_sigma"], pl["roll_pitch_sigma"], LOOSE, LOOSE, LOOSE, pl["z_sigma"]])
    return gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig))


def imu_factor(k: int, pim) -> gtsam.CombinedImuFactor:
    return gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim)


def imu_missing_factors(k: int, dt: float, cfg: dict) -> list:
    ic = cfg["imu"]
    sv = cfg["dropout"]["velocity_random_walk"] * np.sqrt(dt)
    sb = np.sqrt(dt) * np.array([ic["accel_bias_random_walk"]] * 3 + [ic["gyro_bias_random_walk"]] * 3)
    return [gtsam.BetweenFactorVector(V(k - 1), V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sv)),
            gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(),
                                            gtsam.noiseModel.Diagonal.Sigmas(sb))]


def scan_covariance6(rel: np.ndarray, cov3: np.ndarray, min_sigma_xy: float, min_sigma_yaw: float) -> np.ndarray:
    """6x6 Pose3-tangent covariance of a planar ICP result (x, y, theta) with covariance `cov3` over those
    parameters in the frame of the first pose: rotated into the measured pose's own frame (GTSAM's local
    error), plus a floor, and with roll, pitch, z unconstrained (LOOSE).

    The floor is added (independent noise), not a max on the diagonal: in a corridor the yaw marginal is
    large only through its coupling with the inflated along-corridor direction, while yaw given x stays
    tight; only an added term bounds the information in every direction (ICP's small bias accumulates
    over chains of matches otherwise)."""
    c, s = np.cos(rel[2]), np.sin(rel[2])
    J = np.array([[0.0, 0.0, 1.0], [c, s, 0.0], [-s, c, 0.0]])   # (yaw, x', y') <- (dx, dy, dth)
    P = J @ cov3 @ J.T
    P = 0.5 * (P + P.T) + np.diag([min_sigma_yaw ** 2, min_sigma_xy ** 2, min_sigma_xy ** 2])
    cov = np.zeros((6, 6))
    # 1 rad / 1 m: nothing next to the planar sigmas, and a condition number batch marginals can still factor
    cov[0, 0] = cov[1, 1] = cov[5, 5] = SCAN_FREE ** 2
    cov[2:5, 2:5] = P
    return cov


def planar_pose3(rel: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Yaw(float(rel[2])), gtsam.Point3(float(rel[0]), float(rel[1]), 0.0))


def scan_factor(i: int, k: int, rel: np.ndarray, cov6: np.ndarray) -> gtsam.BetweenFactorPose3:
    return gtsam.BetweenFactorPose3(X(i), X(k), planar_pose3(rel), gtsam.noiseModel.Gaussian.Covariance(cov6))


def closure_factor(j: int, k: int, rel: np.ndarray, cov6: np.ndarray, cauchy_k: float) -> gtsam.BetweenFactorPose3:
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(cauchy_k),
                                           gtsam.noiseModel.Gaussian.Covariance(cov6))
    return gtsam.BetweenFactorPose3(X(j), X(k), planar_pose3(rel), noise)


def same_floor_factor(j: int, k: int, roll_pitch_sigma: float, z_sigma: float) -> gtsam.BetweenFactorPose3:
    sig = np.array([roll_pitch_sigma, roll_pitch_sigma, LOOSE, LOOSE, LOOSE, z_sigma])
    return gtsam.BetweenFactorPose3(X(j), X(k), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig))
