//! `chiro gnss`: raw-GNSS tools. `spp` runs single-point positioning on a RINEX observation +
//! navigation pair or on a u-blox UBX log and writes one CSV row per solved epoch.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, bail};
use chiro_estimator::gnss::{EphemerisStore, SppConfig, models, rinex, solve_all, ubx};
use chiro_types::geo::Geodetic;
use chiro_types::gnss::ObservationEpoch;
use clap::{Args, Subcommand};

#[derive(Debug, Args)]
pub struct GnssArgs {
    #[command(subcommand)]
    pub tool: GnssTool,
}

#[derive(Debug, Subcommand)]
pub enum GnssTool {
    /// Single-point positioning (pseudorange least squares) per epoch, written as CSV
    /// `time,x_m,y_m,z_m,lat_deg,lon_deg,height_m,clock_bias_m,num_sats,pdop`.
    Spp {
        /// RINEX observation file.
        #[arg(long, requires = "nav", conflicts_with = "ubx")]
        obs: Option<PathBuf>,
        /// RINEX navigation file.
        #[arg(long)]
        nav: Option<PathBuf>,
        /// u-blox UBX log (RXM-RAWX + RXM-SFRBX) instead of RINEX.
        #[arg(long)]
        ubx: Option<PathBuf>,
        /// Elevation mask in degrees.
        #[arg(long, default_value_t = 10.0)]
        elevation_mask_deg: f64,
        /// C/N0 mask in dB-Hz (0: none; RINEX files often carry no C/N0).
        #[arg(long, default_value_t = 0.0)]
        cn0_mask_dbhz: f64,
        /// Use the dual-frequency ionosphere-free combination where a second band is tracked.
        #[arg(long)]
        iono_free: bool,
        /// Output CSV.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// The broadcast ephemerides of a RINEX navigation file as CSV, one row per Keplerian record:
    /// `sat,toc_week,toc_tow_s,toe_week,toe_tow_s,` (GPS time) the orbit and clock terms as broadcast (SI units, radians),
    /// then the satellite's ECEF position (m) and clock bias (s, with the relativistic term) at
    /// `toc`, as chiro evaluates them. Records chiro skips are reported on stderr.
    Nav {
        /// RINEX 2.10/3.x navigation file.
        #[arg(long)]
        nav: PathBuf,
        /// Output CSV.
        #[arg(short, long)]
        output: PathBuf,
    },
}

pub fn run(args: GnssArgs) -> anyhow::Result<()> {
    match args.tool {
        GnssTool::Spp { obs, nav, ubx: ubx_path, elevation_mask_deg, cn0_mask_dbhz, iono_free, output } => {
            let config =
                SppConfig { elevation_mask_deg, cn0_mask_dbhz, ionosphere_free: iono_free, ..SppConfig::default() };
            config.validate().map_err(|e| anyhow::anyhow!("invalid SPP settings: {e}"))?;
            let (epochs, store) = match (obs, nav, ubx_path) {
                (Some(obs), Some(nav), None) => load_rinex(&obs, &nav)?,
                (None, None, Some(path)) => load_ubx(&path)?,
                _ => bail!("give either --obs FILE --nav FILE or --ubx FILE"),
            };
            write_spp(&epochs, &store, &config, &output)
        }
        GnssTool::Nav { nav, output } => write_nav(&nav, &output),
    }
}

fn write_nav(nav: &std::path::Path, output: &std::path::Path) -> anyhow::Result<()> {
    let n = rinex::read_navigation_file(nav)?;
    for issue in &n.issues {
        eprintln!("warning: {issue}");
    }
    let file = std::fs::File::create(output).with_context(|| format!("creating {}", output.display()))?;
    let mut w = std::io::BufWriter::new(file);
    writeln!(
        w,
        "sat,toc_week,toc_tow_s,toe_week,toe_tow_s,sqrt_a,e,i0,omega0,omega,m0,delta_n,idot,omega_dot,cuc,cus,crc,crs,cic,cis,\
         af0,af1,af2,tgd,iode,x_m,y_m,z_m,clock_bias_s"
    )?;
    for e in &n.kepler {
        let s = e.state_at(&e.toc);
        writeln!(
            w,
            "{},{},{:.3},{},{:.3},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},\
             {:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{},{:.4},{:.4},{:.4},{:.12e}",
            e.sat,
            e.toc.week,
            e.toc.tow_s,
            e.toe.week,
            e.toe.tow_s,
            e.sqrt_a,
            e.e,
            e.i0,
            e.omega0,
            e.omega,
            e.m0,
            e.delta_n,
            e.idot,
            e.omega_dot,
            e.cuc,
            e.cus,
            e.crc,
            e.crs,
            e.cic,
            e.cis,
            e.af0,
            e.af1,
            e.af2,
            e.tgd,
            e.iode,
            s.position.x,
            s.position.y,
            s.position.z,
            e.clock_bias_s(&e.toc)
        )?;
    }
    w.flush().with_context(|| format!("writing {}", output.display()))?;
    eprintln!(
        "{} ephemerides ({} GLONASS records not written) -> {}",
        n.kepler.len(),
        n.glonass.len(),
        output.display()
    );
    Ok(())
}

fn load_rinex(obs: &std::path::Path, nav: &std::path::Path) -> anyhow::Result<(Vec<ObservationEpoch>, EphemerisStore)> {
    let o = rinex::read_observation_file(obs)?;
    for issue in &o.issues {
        tracing::warn!("{issue}");
    }
    let n = rinex::read_navigation_file(nav)?;
    for issue in &n.issues {
        tracing::warn!("{issue}");
    }
    let mut store = EphemerisStore::new();
    for e in n.kepler {
        store.insert(e);
    }
    store.klobuchar = n.klobuchar;
    if store.klobuchar.is_none() {
        tracing::warn!("{}: no ION ALPHA/BETA; using fallback Klobuchar coefficients", nav.display());
        store.klobuchar = Some(models::FALLBACK_KLOBUCHAR);
    }
    tracing::info!("{} epochs, {} ephemerides", o.epochs.len(), store.len());
    Ok((o.epochs, store))
}

fn load_ubx(path: &std::path::Path) -> anyhow::Result<(Vec<ObservationEpoch>, EphemerisStore)> {
    let log = ubx::read_file(path)?;
    for issue in &log.issues {
        tracing::warn!("{issue}");
    }
    let mut store = EphemerisStore::new();
    for e in &log.ephemerides {
        store.insert(*e);
    }
    store.klobuchar = log.klobuchar;
    if store.klobuchar.is_none() {
        tracing::warn!("{}: no GPS ionosphere page in the log; using fallback Klobuchar coefficients", path.display());
        store.klobuchar = Some(models::FALLBACK_KLOBUCHAR);
    }
    tracing::info!(
        "{} RAWX epochs, {} ephemerides decoded, {} damaged frames or messages",
        log.epochs.len(),
        log.ephemerides.len(),
        log.issues.len()
    );
    Ok((log.epochs, store))
}

fn write_spp(
    epochs: &[ObservationEpoch],
    store: &EphemerisStore,
    config: &SppConfig,
    output: &std::path::Path,
) -> anyhow::Result<()> {
    let file = std::fs::File::create(output).with_context(|| format!("creating {}", output.display()))?;
    let mut out = std::io::BufWriter::new(file);
    writeln!(out, "time,x_m,y_m,z_m,lat_deg,lon_deg,height_m,clock_bias_m,num_sats,pdop")?;
    let mut written = 0usize;
    let mut missing: std::collections::BTreeMap<chiro_types::gnss::SatId, usize> = Default::default();
    for (epoch, result) in epochs.iter().zip(solve_all(epochs, store, config)) {
        match result {
            Ok(s) => {
                for sat in &s.missing_ephemeris {
                    *missing.entry(*sat).or_default() += 1;
                }
                let Some(g) = Geodetic::from_ecef(&s.position_ecef) else { continue };
                let p = s.position_ecef;
                writeln!(
                    out,
                    "{},{:.4},{:.4},{:.4},{:.9},{:.9},{:.4},{:.4},{},{:.3}",
                    s.time.to_stamp().to_iso8601(),
                    p.x,
                    p.y,
                    p.z,
                    g.lat_deg(),
                    g.lon_deg(),
                    g.height_m,
                    s.clock_bias_m,
                    s.satellites.len(),
                    s.pdop
                )?;
                written += 1;
            }
            Err(e) => {
                let when = epoch.time.map_or_else(|| "epoch without time".to_owned(), |t| t.to_stamp().to_iso8601());
                tracing::warn!("{when}: no solution: {e}");
            }
        }
    }
    out.flush()?;
    if !missing.is_empty() {
        let list: Vec<String> = missing.iter().map(|(s, n)| format!("{s} ({n} epochs)")).collect();
        tracing::warn!("skipped for want of a valid ephemeris: {}", list.join(", "));
    }
    eprintln!("{written} of {} epochs solved, written to {}", epochs.len(), output.display());
    if written == 0 {
        bail!("no epoch could be solved");
    }
    Ok(())
}
