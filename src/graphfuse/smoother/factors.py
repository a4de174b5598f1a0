"""The factors of the rover graph, built in plain sight (keys X(k) pose, V(k) velocity, B(k) IMU bias).

- CombinedImuFactor(X(k-1), V(k-1), X(k), V(k), B(k-1), B(k)) from GTSAM's own preintegration, with the
  IMU mount from the static TF as body_P_sensor;
- a wheel BetweenFactorPose3(X(k-1), X(k)) from the integrated wheel twist; its (yaw, x, y) covariance is
  propagated from the message covariances;
- a wheel BetweenFactorPose3(X(k-1), X(k)) from the odometry's own pose increment, when the selection fuses
  the odometry pose (x, y, yaw);
- the ground constraint of a rover, its own between factor: relative roll/pitch near zero (tight with
  `two_d_mode`, a random walk on 3D ground so ramps are allowed) and no motion along the body z; with
  `two_d_mode` also an absolute level (attitude) factor;
- IMU orientation: AttitudeFactorPose3 (roll, pitch) and a Huber-robust PoseRotationPrior3D on yaw, or a
  rotation between factor when the orientation is fused differentially;
- a zero-velocity PriorFactorVector(V(k), 0) and a no-rotation between factor while the rover stands;
- while the IMU is missing: a weak velocity random walk BetweenFactorVector(V(k-1), V(k)) and the bias
  random walk BetweenFactorConstantBias, so that V and B stay determined (no "Indeterminate linear system");
- priors on X(k0), V(k0), B(k0) at the start of a segment (keyframe 0, or after a failure reset);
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


def priors(k: int, pose: gtsam.Pose3, v_world: np.ndarray, bias, rot_sigmas, pos_sigma: float, vel_sigma: float,
           bias_sigmas: np.ndarray) -> gtsam.NonlinearFactorGraph:
    """Priors on X(k), V(k), B(k): the start of a segment (keyframe 0, or the keyframe after a reset)."""
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Diagonal.Sigmas(
        np.array([*rot_sigmas, pos_sigma, pos_sigma, pos_sigma]))))
    g.add(gtsam.PriorFactorVector(V(k), np.asarray(v_world, float), gtsam.noiseModel.Isotropic.Sigma(3, vel_sigma)))
    g.add(gtsam.PriorFactorConstantBias(B(k), bias, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(bias_sigmas, float))))
    return g


def wheel_covariance6(delta: np.ndarray, P: np.ndarray, cfg: dict, fused=("x", "y", "yaw"),
                      z_var: float | None = None) -> np.ndarray:
    """6x6 covariance in Pose3 tangent order of the wheel between factor.

    P is over (dx, dy, dth) in the frame of X(k-1); Pose3's local translation error lives in the frame of
    the measured relative pose, so the xy block is rotated by -dth. Components the selection does not fuse
    (e.g. yaw on a skid-steer robot) and roll/pitch get LOOSE; z is LOOSE unless `z_var` (vz fused) is given."""
    w = cfg["wheel"]
    c, s = np.cos(delta[2]), np.sin(delta[2])
    J = np.array([[0.0, 0.0, 1.0], [c, s, 0.0], [-s, c, 0.0]])   # (yaw, x', y') <- (dx, dy, dth)
    Pyxy = J @ P @ J.T
    Pyxy[0, 0] = max(Pyxy[0, 0], w["min_sigma_yaw"] ** 2)
    Pyxy[1, 1] = max(Pyxy[1, 1], w["min_sigma_xy"] ** 2)
    Pyxy[2, 2] = max(Pyxy[2, 2], w["min_sigma_xy"] ** 2)
    for i, name in enumerate(("yaw", "x", "y")):
        if name not in fused:                   # not measured: no information, and no correlation with the rest
            Pyxy[i, :] = Pyxy[:, i] = 0.0
            Pyxy[i, i] = LOOSE ** 2
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = LOOSE ** 2
    cov[5, 5] = LOOSE ** 2 if z_var is None else max(z_var, w["min_sigma_xy"] ** 2)
    cov[2:5, 2:5] = Pyxy
    return cov


def wheel_factor(k: int, delta: np.ndarray, dz: float, cov6: np.ndarray, cfg: dict) -> gtsam.BetweenFactorPose3:
    noise = gtsam.noiseModel.Gaussian.Covariance(cov6)
    w = cfg["wheel"]
    if w["robust"] == "huber":
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(w["robust_k"]), noise)
    elif w["robust"] == "cauchy":
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(w["robust_k"]), noise)
    measured = gtsam.Pose3(gtsam.Rot3.Yaw(float(delta[2])), gtsam.Point3(float(delta[0]), float(delta[1]), float(dz)))
    return gtsam.BetweenFactorPose3(X(k - 1), X(k), measured, noise)


def ground_factor(k: int, roll_pitch_sigma: float, z_sigma: float | None) -> gtsam.BetweenFactorPose3:
    """The ground rover's body-frame constraint between consecutive keyframes: relative roll and pitch near zero
    (tight on a planar world, a random walk on 3D ground) and no motion along its own z (unless None)."""
    z = LOOSE if z_sigma is None else z_sigma
    sig = np.array([roll_pitch_sigma, roll_pitch_sigma, LOOSE, LOOSE, LOOSE, z])
    return gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig))


UP = gtsam.Unit3(np.array([0.0, 0.0, 1.0]))


def attitude_factor(k: int, R_world_base: np.ndarray, sigma: float):
    """Roll and pitch: the world's up direction seen in the body, R^T e_z (gtsam AttitudeFactor: zero error
    when R^T nRef = bMeasured). Yaw is untouched."""
    up_body = np.asarray(R_world_base).T @ np.array([0.0, 0.0, 1.0])
    return gtsam.AttitudeFactorPose3(X(k), UP, gtsam.noiseModel.Isotropic.Sigma(2, sigma), gtsam.Unit3(up_body))


def yaw_factor(k: int, R_world_base: np.ndarray, sigma: float, huber_k: float):
    """Yaw: a rotation prior whose error (body frame, Logmap(R_m^T R)) is weighted on its z component only,
    behind a Huber kernel (a magnetometer near steel gives outliers)."""
    base = gtsam.noiseModel.Diagonal.Sigmas(np.array([LOOSE, LOOSE, sigma]))
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), base)
    return gtsam.PoseRotationPrior3D(X(k), gtsam.Rot3(np.asarray(R_world_base)), noise)


def rotation_between_factor(k: int, R_rel: np.ndarray, sigmas: np.ndarray) -> gtsam.BetweenFactorPose3:
    """Differential orientation: the relative rotation of consecutive keyframes, translation free."""
    sig = np.array([*sigmas, LOOSE, LOOSE, LOOSE])
    return gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(gtsam.Rot3(np.asarray(R_rel)), np.zeros(3)),
                                    gtsam.noiseModel.Diagonal.Sigmas(sig))


def zero_velocity_factor(k: int, sigma: float) -> gtsam.PriorFactorVector:
    return gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sigma))


def no_rotation_factor(k: int, sigma: float) -> gtsam.BetweenFactorPose3:
    """A standing rover does not rotate: relative rotation of X(k-1), X(k) near identity, translation free (the
    zero-velocity factor and the wheels carry it)."""
    sig = np.array([sigma, sigma, sigma, LOOSE, LOOSE, LOOSE])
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


def scan_covariance6(rel: np.ndarray, cov3: np.ndarray, min_sigma_xy: float, min_sigma_yaw: float,
                     sigma_yaw_per_rad: float = 0.0) -> np.ndarray:
    """6x6 Pose3-tangent covariance of a planar ICP result (x, y, theta) with covariance `cov3` over those
    parameters in the frame of the first pose: rotated into the measured pose's own frame (GTSAM's local
    error), plus a floor, and with roll, pitch, z unconstrained (LOOSE).

    The floor is added (independent noise), not a max on the diagonal: in a corridor the yaw marginal is
    large only through its coupling with the inflated along-corridor direction, while yaw given x stays
    tight; only an added term bounds the information in every direction (ICP's small bias accumulates
    over chains of matches otherwise). `sigma_yaw_per_rad` adds a yaw term proportional to the matched rotation
    |rel[2]|: ICP under-measures rotation by about 0.5 % (a bias met only while turning)."""
    c, s = np.cos(rel[2]), np.sin(rel[2])
    J = np.array([[0.0, 0.0, 1.0], [c, s, 0.0], [-s, c, 0.0]])   # (yaw, x', y') <- (dx, dy, dth)
    P = J @ cov3 @ J.T
    var_yaw = min_sigma_yaw ** 2 + (sigma_yaw_per_rad * float(rel[2])) ** 2
    P = 0.5 * (P + P.T) + np.diag([var_yaw, min_sigma_xy ** 2, min_sigma_xy ** 2])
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
