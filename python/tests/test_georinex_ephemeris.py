"""chiro's RINEX navigation reader against georinex (the peer reader), on the real GEONET file
`../shared/data/gnss-rinex/07590920.05n`: `chiro gnss nav` writes every Keplerian record it
parsed; each must be a record georinex reads at the same satellite and time of clock, with the
same broadcast terms, and chiro's satellite position at toc must be the IS-GPS-200 orbit of those
terms (evaluated here independently, with Kepler's equation iterated to convergence).

georinex's own `keplerian2ecef` is not the position oracle: it takes a single fixed-point step of
Kepler's equation (E = M + e sin M), which is off by hundreds of metres along track.

The binary is `CHIRO_BIN`, else `target/debug/chiro` or `target/release/chiro` of this checkout;
the data folder `CHIRO_DATA_DIR`, else `../shared/data`. Without either the test is skipped.
"""

import csv
import math
import os
import subprocess
from pathlib import Path

import pytest

gr = pytest.importorskip("georinex")
np = pytest.importorskip("numpy")

REPO = Path(__file__).resolve().parents[2]
GM = 3.986005e14  # IS-GPS-200 (what chiro uses for GPS)
OMEGA_E = 7.2921151467e-5

# chiro's CSV column -> georinex variable
FIELDS = {
    "sqrt_a": "sqrtA",
    "e": "Eccentricity",
    "i0": "Io",
    "omega0": "Omega0",
    "omega": "omega",
    "m0": "M0",
    "delta_n": "DeltaN",
    "idot": "IDOT",
    "omega_dot": "OmegaDot",
    "cuc": "Cuc",
    "cus": "Cus",
    "crc": "Crc",
    "crs": "Crs",
    "cic": "Cic",
    "cis": "Cis",
    "af0": "SVclockBias",
    "af1": "SVclockDrift",
    "af2": "SVclockDriftRate",
    "tgd": "TGD",
    "iode": "IODE",
    "toe_tow_s": "Toe",
}


def _nav_file():
    data = Path(os.environ.get("CHIRO_DATA_DIR", REPO.parent / "shared" / "data"))
    nav = data / "gnss-rinex" / "07590920.05n"
    return nav if nav.is_file() else None


def _orbit(p, tk):
    """ECEF position (m) from broadcast terms `p` at `tk` s after toe (IS-GPS-200 table 20-IV)."""
    a = p["sqrtA"] ** 2
    n = math.sqrt(GM / a**3) + p["DeltaN"]
    m = p["M0"] + n * tk
    e_anom = m
    for _ in range(50):
        step = (e_anom - p["Eccentricity"] * math.sin(e_anom) - m) / (1 - p["Eccentricity"] * math.cos(e_anom))
        e_anom -= step
        if abs(step) < 1e-15:
            break
    e = p["Eccentricity"]
    nu = math.atan2(math.sqrt(1 - e * e) * math.sin(e_anom), math.cos(e_anom) - e)
    phi = nu + p["omega"]
    u = phi + p["Cuc"] * math.cos(2 * phi) + p["Cus"] * math.sin(2 * phi)
    r = a * (1 - e * math.cos(e_anom)) + p["Crc"] * math.cos(2 * phi) + p["Crs"] * math.sin(2 * phi)
    i = p["Io"] + p["IDOT"] * tk + p["Cic"] * math.cos(2 * phi) + p["Cis"] * math.sin(2 * phi)
    om = p["Omega0"] + (p["OmegaDot"] - OMEGA_E) * tk - OMEGA_E * p["Toe"]
    x, y = r * math.cos(u), r * math.sin(u)
    return np.array(
        [x * math.cos(om) - y * math.cos(i) * math.sin(om), x * math.sin(om) + y * math.cos(i) * math.cos(om), y * math.sin(i)]
    )


def test_chiro_nav_reader_matches_georinex(tmp_path, chiro_binary):
    exe, nav_path = chiro_binary, _nav_file()
    if exe is None:
        pytest.skip("no chiro binary: build it (cargo build) or set CHIRO_BIN")
    if nav_path is None:
        pytest.skip("no ../shared/data/gnss-rinex/07590920.05n (set CHIRO_DATA_DIR)")
    out = tmp_path / "nav.csv"
    run = subprocess.run([exe, "gnss", "nav", "--nav", str(nav_path), "-o", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(out.open()))
    nav = gr.load(nav_path)
    # georinex's records: one per (sv, time) with a value.
    theirs = int(np.isfinite(nav["sqrtA"].values).sum())
    assert len(rows) == theirs, f"chiro read {len(rows)} Keplerian records, georinex {theirs}"
    gps_epoch = np.datetime64("1980-01-06T00:00:00")
    worst_rel = {}
    worst_pos = 0.0
    for r in rows:
        toc = gps_epoch + np.timedelta64(int(r["toc_week"]) * 604800 + round(float(r["toc_tow_s"])), "s")
        rec = nav.sel(sv=r["sat"], time=toc)
        p = {k: float(rec[k]) for k in FIELDS.values()}
        assert math.isfinite(p["sqrtA"]), f"{r['sat']} at {toc}: georinex has no record there"
        for ours, name in FIELDS.items():
            a, b = float(r[ours]), p[name]
            rel = abs(a - b) / abs(b) if b != 0 else abs(a)
            worst_rel[ours] = max(worst_rel.get(ours, 0.0), rel)
        assert int(r["toe_week"]) == int(float(rec["GPSWeek"])), r["sat"]
        # The position at toc from these terms, against chiro's.
        tk = (float(r["toc_week"]) - float(r["toe_week"])) * 604800 + float(r["toc_tow_s"]) - float(r["toe_tow_s"])
        ours_pos = np.array([float(r["x_m"]), float(r["y_m"]), float(r["z_m"])])
        worst_pos = max(worst_pos, float(np.linalg.norm(ours_pos - _orbit(p, tk))))
    print(f"{len(rows)} records; worst relative field difference {max(worst_rel.values()):.1e}; "
          f"worst position difference {worst_pos * 1e3:.3f} mm")
    # chiro writes 13 significant digits; the file has 12.
    for k, v in worst_rel.items():
        assert v < 1e-11, f"{k}: relative difference {v:.1e} from georinex"
    assert worst_pos < 1e-3, f"satellite position differs from the IS-GPS-200 orbit by {worst_pos:.4f} m"
