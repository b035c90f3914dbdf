//! Preintegrates an IMU CSV and prints the result as one JSON object, to check chiro against
//! GTSAM (or anything else) on your own IMU.
//!
//! ```text
//! cargo run -p chiro-estimator --example preintegrate -- imu.csv [--accel-sigma A]
//!     [--gyro-sigma G] [--integration-sigma I] [--accel-bias x,y,z] [--gyro-bias x,y,z]
//! ```
//!
//! Rows are `t,ax,ay,az,gx,gy,gz` (s, m/s², rad/s); a header line or `#` comments are
//! skipped. Each row's measurement holds until the next row's time, so N rows give N−1 steps.
//! `cov` is 9×9 row-major in GTSAM's order (rotation, position, velocity); the bias Jacobians
//! are 9×3 row-major in the same order.

use std::process::ExitCode;

use chiro_estimator::preintegration::{ImuBias, ImuNoise, Preintegrated};
use nalgebra::{DMatrix, Vector3};

fn parse_vec3(s: &str) -> Result<Vector3<f64>, String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|e| format!("`{s}`: {e}"))?;
    match v.as_slice() {
        [x, y, z] => Ok(Vector3::new(*x, *y, *z)),
        _ => Err(format!("`{s}`: expected x,y,z")),
    }
}

fn json_array(values: impl IntoIterator<Item = f64>) -> String {
    let items: Vec<String> = values.into_iter().map(|v| format!("{v:e}")).collect();
    format!("[{}]", items.join(","))
}

fn run() -> Result<String, String> {
    let mut args = std::env::args().skip(1);
    let mut path = None;
    let mut noise = ImuNoise { integration_sigma: 0.0, ..ImuNoise::default() };
    let mut bias = ImuBias::default();
    while let Some(a) = args.next() {
        let mut value = || args.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--accel-sigma" => noise.accel_sigma = value()?.parse().map_err(|e| format!("--accel-sigma: {e}"))?,
            "--gyro-sigma" => noise.gyro_sigma = value()?.parse().map_err(|e| format!("--gyro-sigma: {e}"))?,
            "--integration-sigma" => {
                noise.integration_sigma = value()?.parse().map_err(|e| format!("--integration-sigma: {e}"))?
            }
            "--accel-bias" => bias.accel = parse_vec3(&value()?)?,
            "--gyro-bias" => bias.gyro = parse_vec3(&value()?)?,
            _ if path.is_none() && !a.starts_with("--") => path = Some(a),
            _ => return Err(format!("unexpected argument `{a}`")),
        }
    }
    noise.validate()?;
    let path = path.ok_or("usage: preintegrate <imu.csv> [options]")?;
    let text = std::fs::read_to_string(&path).map_err(|e| format!("cannot read {path}: {e}"))?;
    let mut pim = Preintegrated::new(noise, bias);
    let mut previous: Option<(f64, Vector3<f64>, Vector3<f64>)> = None;
    let mut skipped = 0usize;
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Result<Vec<f64>, _> = line.split(',').map(|f| f.trim().parse::<f64>()).collect();
        let Ok(f) = fields else {
            if n == 0 {
                continue; // a header
            }
            return Err(format!("{path}:{}: not seven numbers", n + 1));
        };
        let [t, ax, ay, az, gx, gy, gz] = f.as_slice() else {
            return Err(format!("{path}:{}: {} fields, expected 7", n + 1, f.len()));
        };
        let (accel, gyro) = (Vector3::new(*ax, *ay, *az), Vector3::new(*gx, *gy, *gz));
        if let Some((t0, a0, g0)) = previous
            && let Err(e) = pim.integrate(&a0, &g0, *t - t0)
        {
            eprintln!("warning: {path}:{}: {e}; skipped", n + 1);
            skipped += 1;
            if *t <= t0 || t.is_nan() {
                continue; // keep the earlier time as the start of the next step
            }
        }
        previous = Some((*t, accel, gyro));
    }
    if skipped > 0 {
        eprintln!("warning: {skipped} steps skipped");
    }
    let j = pim.bias_jacobians();
    // GTSAM order (rotation, position, velocity) for the 9×3 Jacobians.
    let stack = |r: nalgebra::Matrix3<f64>, p: nalgebra::Matrix3<f64>, v: nalgebra::Matrix3<f64>| {
        let mut m = DMatrix::<f64>::zeros(9, 3);
        m.view_mut((0, 0), (3, 3)).copy_from(&r);
        m.view_mut((3, 0), (3, 3)).copy_from(&p);
        m.view_mut((6, 0), (3, 3)).copy_from(&v);
        json_array(m.transpose().iter().copied())
    };
    let z = nalgebra::Matrix3::zeros();
    Ok(format!(
        "{{\"delta_R\":{},\"delta_v\":{},\"delta_p\":{},\"dt\":{:e},\"num_steps\":{},\"cov\":{},\"H_bias_acc\":{},\"H_bias_omega\":{}}}",
        json_array(pim.delta_r().matrix().transpose().iter().copied()),
        json_array(pim.delta_v().iter().copied()),
        json_array(pim.delta_p().iter().copied()),
        pim.dt_s(),
        pim.num_samples(),
        json_array(pim.covariance_gtsam_order().transpose().iter().copied()),
        stack(z, j.d_p_d_ba, j.d_v_d_ba),
        stack(j.d_r_d_bg, j.d_p_d_bg, j.d_v_d_bg),
    ))
}

fn main() -> ExitCode {
    match run() {
        Ok(json) => {
            println!("{json}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("Error: {e}");
            ExitCode::FAILURE
        }
    }
}
