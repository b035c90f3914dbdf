//! What `chiro export` takes out of a run's log: the trajectory in geodetic coordinates, the
//! last scene graph, the label images. The channel names are [`crate::import::topics`].

use std::path::{Path, PathBuf};

use chiro_types::geo::{EnuFrame, Geodetic};

use crate::import::topics;
use crate::log::{LogError, LogMessage};
use crate::wire::{self, ImageMsg, NavSatFixMsg, PoseStampedMsg};

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The log cannot be read.
    #[error(transparent)]
    Log(#[from] LogError),
    /// A message does not decode.
    #[error("{path}: message {index} on {topic}: {cause}")]
    Decode {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: &'static str,
        /// Index among the topic's messages.
        index: usize,
        /// What is wrong.
        cause: String,
    },
    /// The log has nothing of the kind.
    #[error("{path}: {what}")]
    Missing {
        /// The log.
        path: PathBuf,
        /// What is missing.
        what: String,
    },
    /// Writing an output file.
    #[error("{path}: {cause}")]
    Write {
        /// The output.
        path: PathBuf,
        /// The cause.
        cause: String,
    },
}

/// Where the geodetic trajectory came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LlhSource {
    /// `/chiro/pose` in the ENU frame of `/chiro/enu_origin`.
    PosesAtEnuOrigin,
    /// The `/fix` NavSatFix messages themselves (fixes with status ≥ 0).
    Fixes,
}

fn of_topic<'a>(msgs: &'a [LogMessage], topic: &'a str) -> impl Iterator<Item = &'a LogMessage> + 'a {
    msgs.iter().filter(move |m| m.topic == topic)
}

/// The trajectory as (time s, geodetic) rows: `/chiro/pose` through `/chiro/enu_origin` when
/// the log has both, else the `/fix` fixes.
pub fn trajectory_llh(path: &Path) -> Result<(LlhSource, Vec<(f64, Geodetic)>), ExportError> {
    let msgs = crate::log::read_messages(path)?;
    let decode_err = |topic: &'static str, index: usize, e: wire::WireError| ExportError::Decode {
        path: path.to_owned(),
        topic,
        index,
        cause: e.to_string(),
    };
    let origin = match of_topic(&msgs, topics::ENU_ORIGIN).next() {
        Some(m) => Some(wire::decode::<NavSatFixMsg>(&m.data).map_err(|e| decode_err(topics::ENU_ORIGIN, 0, e))?),
        None => None,
    };
    let has_poses = of_topic(&msgs, topics::POSE).next().is_some();
    if let (Some(o), true) = (origin, has_poses) {
        let geo = Geodetic::from_deg(o.latitude_deg, o.longitude_deg, o.altitude_m);
        if !(geo.lat.is_finite() && geo.lon.is_finite() && geo.height_m.is_finite()) {
            return Err(ExportError::Missing { path: path.to_owned(), what: "non-finite ENU origin".into() });
        }
        let enu = EnuFrame::new(geo);
        let mut rows = Vec::new();
        for (i, m) in of_topic(&msgs, topics::POSE).enumerate() {
            let p: PoseStampedMsg = wire::decode(&m.data).map_err(|e| decode_err(topics::POSE, i, e))?;
            let ecef = enu.to_ecef(&nalgebra::Vector3::new(p.position.x, p.position.y, p.position.z));
            let g = Geodetic::from_ecef(&ecef).ok_or_else(|| ExportError::Decode {
                path: path.to_owned(),
                topic: topics::POSE,
                index: i,
                cause: "position is not finite".into(),
            })?;
            rows.push((p.header.stamp().as_secs_f64(), g));
        }
        return Ok((LlhSource::PosesAtEnuOrigin, rows));
    }
    let mut rows = Vec::new();
    for (i, m) in of_topic(&msgs, topics::FIX).enumerate() {
        let f: NavSatFixMsg = wire::decode(&m.data).map_err(|e| decode_err(topics::FIX, i, e))?;
        let finite = f.latitude_deg.is_finite() && f.longitude_deg.is_finite() && f.altitude_m.is_finite();
        if f.status >= 0 && finite {
            rows.push((
                f.header.stamp().as_secs_f64(),
                Geodetic::from_deg(f.latitude_deg, f.longitude_deg, f.altitude_m),
            ));
        }
    }
    if rows.is_empty() {
        return Err(ExportError::Missing {
            path: path.to_owned(),
            what: format!(
                "no geodetic trajectory: neither {} with {} nor fixes on {}",
                topics::POSE,
                topics::ENU_ORIGIN,
                topics::FIX
            ),
        });
    }
    Ok((LlhSource::Fixes, rows))
}

/// Writes `time,lat_deg,lon_deg,height_m` CSV rows.
pub fn write_llh_csv(rows: &[(f64, Geodetic)], out: &mut impl std::io::Write) -> std::io::Result<()> {
    writeln!(out, "time,lat_deg,lon_deg,height_m")?;
    for (t, g) in rows {
        writeln!(out, "{t:.9},{:.9},{:.9},{:.4}", g.lat_deg(), g.lon_deg(), g.height_m)?;
    }
    Ok(())
}

/// The last scene graph of the log (`/chiro/hsg`: a `std_msgs/String` in CDR, or the JSON
/// itself on a `json` channel), as its JSON text, and how many there were.
pub fn last_scene_graph(path: &Path) -> Result<(Vec<u8>, usize), ExportError> {
    let msgs = crate::log::read_messages(path)?;
    let graphs: Vec<&LogMessage> = of_topic(&msgs, topics::HSG).collect();
    let Some(last) = graphs.last() else {
        return Err(ExportError::Missing {
            path: path.to_owned(),
            what: format!("no scene graph on {} (enable the [hsg] stage of chiro run)", topics::HSG),
        });
    };
    if last.message_encoding == wire::CDR_ENCODING {
        let msg: wire::StringMsg = wire::decode(&last.data).map_err(|e| ExportError::Decode {
            path: path.to_owned(),
            topic: topics::HSG,
            index: graphs.len() - 1,
            cause: e.to_string(),
        })?;
        return Ok((msg.data.into_bytes(), graphs.len()));
    }
    Ok((last.data.clone(), graphs.len()))
}

/// Writes each `/chiro/labels` image as an 8-bit PNG `labels-NNNNNN.png` into `dir` (created);
/// returns how many.
pub fn label_images(path: &Path, dir: &Path) -> Result<usize, ExportError> {
    let msgs = crate::log::read_messages(path)?;
    let labels: Vec<&LogMessage> = of_topic(&msgs, topics::LABELS).collect();
    if labels.is_empty() {
        return Err(ExportError::Missing {
            path: path.to_owned(),
            what: format!("no label images on {} (enable the [segnet] stage of chiro run)", topics::LABELS),
        });
    }
    std::fs::create_dir_all(dir).map_err(|e| ExportError::Write { path: dir.to_owned(), cause: e.to_string() })?;
    for (i, m) in labels.iter().enumerate() {
        let bad = |cause: String| ExportError::Decode { path: path.to_owned(), topic: topics::LABELS, index: i, cause };
        let img: ImageMsg = wire::decode(&m.data).map_err(|e| bad(e.to_string()))?;
        if img.encoding != "mono8" && img.encoding != "8UC1" {
            return Err(bad(format!("encoding {:?}, expected mono8", img.encoding)));
        }
        let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
        if step < w || img.data.len() < step.saturating_mul(h) {
            return Err(bad(format!("{w}x{h} with step {step} needs more than {} bytes", img.data.len())));
        }
        let mut px = Vec::with_capacity(w * h);
        for row in img.data.chunks(step).take(h) {
            px.extend_from_slice(row.get(..w).unwrap_or_default());
        }
        let buf = image::GrayImage::from_raw(img.width, img.height, px).ok_or_else(|| bad("size".into()))?;
        let file = dir.join(format!("labels-{i:06}.png"));
        buf.save(&file).map_err(|e| ExportError::Write { path: file.clone(), cause: e.to_string() })?;
    }
    Ok(labels.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::LogWriter;
    use crate::wire::{Header, Quaternion, Vector3};

    fn h(sec: i32) -> Header {
        Header { sec, nanosec: 0, frame_id: "world".into() }
    }

    #[test]
    fn llh_from_poses_at_the_origin_and_from_fixes() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("l.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        let origin = NavSatFixMsg {
            header: h(0),
            latitude_deg: 35.0,
            longitude_deg: 139.0,
            altitude_m: 40.0,
            ..Default::default()
        };
        w.write_ros(topics::ENU_ORIGIN, 0, &origin).unwrap();
        for (i, (e, n, u)) in
            [(0.0, 0.0, 0.0), (0.0, 0.0, 10.0), (1000.0, 0.0, 0.0), (0.0, 1000.0, 0.0)].iter().enumerate()
        {
            let p = PoseStampedMsg {
                header: h(i as i32),
                position: Vector3 { x: *e, y: *n, z: *u },
                orientation: Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
            };
            w.write_ros(topics::POSE, i as u64, &p).unwrap();
        }
        w.finish().unwrap();
        let (src, rows) = trajectory_llh(&path).unwrap();
        assert_eq!(src, LlhSource::PosesAtEnuOrigin);
        let g = |i: usize| (rows[i].1.lat_deg(), rows[i].1.lon_deg(), rows[i].1.height_m);
        assert!((g(0).0 - 35.0).abs() < 1e-9 && (g(0).1 - 139.0).abs() < 1e-9 && (g(0).2 - 40.0).abs() < 1e-6);
        assert!((g(1).2 - 50.0).abs() < 1e-6 && (g(1).0 - 35.0).abs() < 1e-9);
        // WGS-84 radii at 35°: prime vertical N and meridian M (textbook formulas).
        let (a, e2) = (6_378_137.0f64, 0.006_694_379_990_14f64);
        let s = 35f64.to_radians().sin();
        let big_n = a / (1.0 - e2 * s * s).sqrt();
        let big_m = a * (1.0 - e2) / (1.0 - e2 * s * s).powf(1.5);
        // The origin is 40 m above the ellipsoid: the circle of latitude there has radius (N + h) cos φ.
        let dlon = (1000.0f64 / ((big_n + 40.0) * 35f64.to_radians().cos())).atan().to_degrees();
        assert!((g(2).1 - 139.0 - dlon).abs() < 1e-7 * dlon, "{} vs {dlon}", g(2).1 - 139.0);
        let dlat = (1000.0 / (big_m + 40.0)).to_degrees();
        assert!((g(3).0 - 35.0 - dlat).abs() < 1e-3 * dlat, "{} vs {dlat}", g(3).0 - 35.0);
        let mut csv = Vec::new();
        write_llh_csv(&rows, &mut csv).unwrap();
        let text = String::from_utf8(csv).unwrap();
        assert!(
            text.starts_with("time,lat_deg,lon_deg,height_m\n0.000000000,35.000000000,139.000000000,40.0000\n"),
            "{text}"
        );

        // Without an origin: the fixes, skipping the ones without a fix.
        let path = tmp.path().join("f.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        for (i, status) in [0i8, -1, 2].iter().enumerate() {
            let f = NavSatFixMsg {
                header: h(i as i32),
                status: *status,
                latitude_deg: 1.0 + i as f64,
                ..Default::default()
            };
            w.write_ros(topics::FIX, i as u64, &f).unwrap();
        }
        w.finish().unwrap();
        let (src, rows) = trajectory_llh(&path).unwrap();
        assert_eq!(src, LlhSource::Fixes);
        assert_eq!(rows.iter().map(|r| r.1.lat_deg().round() as i32).collect::<Vec<_>>(), vec![1, 3]);
    }

    #[test]
    fn scene_graph_and_labels_or_a_clear_error() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("g.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        for (t, text) in [(1u64, "{\"v\":1}"), (2, "{\"v\":2}")] {
            let id = w.channel(topics::HSG, "json", None).unwrap();
            w.write(id, t, text.as_bytes()).unwrap();
        }
        let px: Vec<u8> = (0..12).collect();
        // 3x3 labels in rows of 4 bytes (one byte of padding per row).
        let img = ImageMsg {
            header: h(1),
            height: 3,
            width: 3,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: 4,
            data: &px,
        };
        w.write_ros(topics::LABELS, 1, &img).unwrap();
        w.finish().unwrap();
        let (graph, n) = last_scene_graph(&path).unwrap();
        assert_eq!((graph.as_slice(), n), (&b"{\"v\":2}"[..], 2));
        let dir = tmp.path().join("labels");
        assert_eq!(label_images(&path, &dir).unwrap(), 1);
        let back = image::open(dir.join("labels-000000.png")).unwrap().into_luma8();
        assert_eq!(back.as_raw(), &vec![0, 1, 2, 4, 5, 6, 8, 9, 10]);

        let empty = tmp.path().join("e.mcap");
        LogWriter::create(&empty).unwrap().finish().unwrap();
        let e = last_scene_graph(&empty).unwrap_err().to_string();
        assert!(e.contains("e.mcap") && e.contains(topics::HSG), "{e}");
        let e = label_images(&empty, &dir).unwrap_err().to_string();
        assert!(e.contains(topics::LABELS), "{e}");
        let e = trajectory_llh(&empty).unwrap_err().to_string();
        assert!(e.contains(topics::ENU_ORIGIN) && e.contains(topics::FIX), "{e}");
    }
}
