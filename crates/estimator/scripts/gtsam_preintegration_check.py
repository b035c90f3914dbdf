"""Cross-check chiro's IMU preintegration against GTSAM (PyPI `gtsam`) on the KITTI IMU.

Usage (from the repository root, with the project venv holding gtsam and numpy):
    .venv/bin/python crates/estimator/scripts/gtsam_preintegration_check.py [first_row] [num_rows]

Writes the rows as `t,ax,ay,az,gx,gy,gz`, runs `cargo run -p chiro-estimator --example
preintegrate` on them, integrates the same steps with gtsam.PreintegratedImuMeasurements (the
PyPI build: tangent-space preintegration) and prints the differences.
"""

import json
import os
import subprocess
import sys
import tempfile

import gtsam
import numpy as np

DATA = os.environ.get("CHIRO_DATA_DIR", os.path.join(os.path.dirname(__file__), "../../../../shared/data"))
ACCEL_SIGMA, GYRO_SIGMA = 0.01, 1.75e-4  # KittiEquivBiasedImu_metadata.txt


def main():
    first = int(sys.argv[1]) if len(sys.argv) > 1 else 1
    count = int(sys.argv[2]) if len(sys.argv) > 2 else 101
    rows = np.loadtxt(os.path.join(DATA, "imu-gps-kitti/KittiEquivBiasedImu.txt"), skiprows=1)[first : first + count]
    with tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False) as f:
        for r in rows:
            f.write(",".join(repr(float(v)) for v in [r[0], *r[2:8]]) + "\n")
        path = f.name
    out = subprocess.run(
        ["cargo", "run", "-q", "-p", "chiro-estimator", "--example", "preintegrate", "--", path,
         "--accel-sigma", str(ACCEL_SIGMA), "--gyro-sigma", str(GYRO_SIGMA)],
        check=True, capture_output=True, text=True,
    ).stdout
    chiro = json.loads(out)

    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(np.eye(3) * ACCEL_SIGMA**2)
    params.setGyroscopeCovariance(np.eye(3) * GYRO_SIGMA**2)
    params.setIntegrationCovariance(np.eye(3) * 0.0)
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for k in range(len(rows) - 1):
        pim.integrateMeasurement(rows[k, 2:5], rows[k, 5:8], rows[k + 1, 0] - rows[k, 0])

    dr_chiro = np.array(chiro["delta_R"]).reshape(3, 3)
    dr_gtsam = pim.deltaRij().matrix()
    rot_err = np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(dr_gtsam.T @ dr_chiro)))
    dv = np.linalg.norm(np.array(chiro["delta_v"]) - pim.deltaVij())
    dp = np.linalg.norm(np.array(chiro["delta_p"]) - pim.deltaPij())
    cov_right = np.array(chiro["cov"]).reshape(9, 9)
    # chiro's rotation error is the right perturbation at the end, dR_true = dR Exp(dphi); the
    # tangent-space GTSAM build keeps the covariance of theta with dR = Exp(theta), and
    # dphi = Jr(theta) dtheta. Map chiro's into theta coordinates before comparing.
    theta = gtsam.Rot3.Logmap(gtsam.Rot3(dr_chiro))
    t = np.linalg.norm(theta)
    k = np.array([[0, -theta[2], theta[1]], [theta[2], 0, -theta[0]], [-theta[1], theta[0], 0]])
    jr = np.eye(3) - (1 - np.cos(t)) / t**2 * k + (t - np.sin(t)) / t**3 * k @ k if t > 1e-9 else np.eye(3)
    to_theta = np.eye(9)
    to_theta[:3, :3] = np.linalg.inv(jr)
    cov_c = to_theta @ cov_right @ to_theta.T
    print(f"  total rotation {t:.3f} rad")
    cov_g = pim.preintMeasCov()
    diag_rel = np.abs(np.diag(cov_c) - np.diag(cov_g)) / np.abs(np.diag(cov_g))
    full_rel = np.linalg.norm(cov_c - cov_g) / np.linalg.norm(cov_g)
    print(f"rows {first}..{first + count - 1}: {chiro['num_steps']} steps over {chiro['dt']:.3f} s")
    print(f"  |Log(dR_gtsam^T dR_chiro)| = {rot_err:.3e} rad, |dv| diff = {dv:.3e} m/s, |dp| diff = {dp:.3e} m")
    names = ["rx", "ry", "rz", "px", "py", "pz", "vx", "vy", "vz"]
    worst = int(np.argmax(diag_rel))
    print(f"  covariance: max relative diagonal difference {diag_rel.max():.3e} (at {names[worst]}:"
          f" chiro {cov_c[worst, worst]:.4e}, gtsam {cov_g[worst, worst]:.4e}), Frobenius relative {full_rel:.3e}")
    try:
        h_acc = np.array(chiro["H_bias_acc"]).reshape(9, 3)
        h_gyro = np.array(chiro["H_bias_omega"]).reshape(9, 3)
        ga, gg = pim.preintegrated_H_biasAcc(), pim.preintegrated_H_biasOmega()
        print(f"  bias Jacobians: relative difference acc {np.linalg.norm(h_acc - ga) / np.linalg.norm(ga):.3e},"
              f" gyro {np.linalg.norm(h_gyro - gg) / np.linalg.norm(gg):.3e}")
    except AttributeError:
        print("  (this gtsam build does not expose the tangent-space bias Jacobians)")


if __name__ == "__main__":
    main()
