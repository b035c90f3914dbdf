//! Dumps what the UBX reader decodes, for comparison with another decoder (pyubx2):
//! one CSV line per RXM-RAWX measurement, `rawx,tow_s,week,system,sv,signal,pseudorange_m,
//! carrier_phase_cycles,doppler_hz,cn0_dbhz,lock_time_s`, then one per decoded ephemeris.
//!
//! `cargo run -p chiro-estimator --example ubx_dump -- gnss_1730.ubx > dump.csv`

use std::process::ExitCode;

use chiro_estimator::gnss::ubx;

fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| format!("{x:.6}"))
}

fn main() -> ExitCode {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: ubx_dump <file.ubx>");
        return ExitCode::FAILURE;
    };
    let log = match ubx::read_file(std::path::Path::new(&path)) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("Error: {e}");
            return ExitCode::FAILURE;
        }
    };
    for issue in &log.issues {
        eprintln!("warning: {issue}");
    }
    for e in &log.epochs {
        let Some(t) = e.time else { continue };
        for o in &e.observations {
            println!(
                "rawx,{:.6},{},{},{},{},{},{},{},{},{}",
                t.tow_s,
                t.week,
                o.sat.system.letter(),
                o.sat.prn,
                o.signal,
                opt(o.pseudorange_m),
                opt(o.carrier_phase_cycles),
                opt(o.doppler_hz),
                opt(o.cn0_dbhz),
                opt(o.lock_time_s)
            );
        }
    }
    for k in &log.ephemerides {
        println!(
            "eph,{},{},{:.3},{:e},{:e},{:.6},{:e},{:e},{:e}",
            k.sat, k.iode, k.toe.tow_s, k.af0, k.af1, k.sqrt_a, k.e, k.m0, k.tgd
        );
    }
    ExitCode::SUCCESS
}
