//! Procedural textures: hash-based value noise and per-class surface patterns, so that a feature
//! tracker finds corners and a network sees class-typical appearance. Everything is a pure
//! function of its inputs (no state), so rendering is identical for any thread count.

use crate::scene::Class;

/// SplitMix64 finaliser: a well-mixed 64-bit hash.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a few integers.
pub fn hash3(a: u64, b: u64, c: u64) -> u64 {
    mix64(mix64(mix64(a) ^ b) ^ c)
}

/// A uniform value in [0, 1) from a hash.
pub fn unit(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// A standard normal value from two hashes (Box–Muller).
pub fn gaussian(h: u64) -> f32 {
    let u1 = (unit(h) + 1.0 / (1u64 << 25) as f32).min(1.0);
    let u2 = unit(mix64(h));
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

fn lattice(ix: i64, iy: i64, salt: u64) -> f32 {
    unit(hash3(ix as u64, iy as u64, salt))
}

/// Smooth 2-D value noise in [0, 1) at lattice spacing 1.
pub fn value_noise(x: f32, y: f32, salt: u64) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = lattice(ix, iy, salt);
    let b = lattice(ix + 1, iy, salt);
    let c = lattice(ix, iy + 1, salt);
    let d = lattice(ix + 1, iy + 1, salt);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Three octaves of value noise, in [0, 1).
pub fn fbm(x: f32, y: f32, salt: u64) -> f32 {
    0.5 * value_noise(x, y, salt)
        + 0.3 * value_noise(2.1 * x, 2.1 * y, salt ^ 1)
        + 0.2 * value_noise(4.3 * x, 4.3 * y, salt ^ 2)
}

fn scale(c: [f32; 3], s: f32) -> [f32; 3] {
    [c[0] * s, c[1] * s, c[2] * s]
}

fn lerp(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

/// `true` within `width` of a grid line of period `period` (metres).
fn grid_line(u: f32, period: f32, width: f32) -> bool {
    let f = (u / period).rem_euclid(1.0) * period;
    f < width || f > period - width
}

/// The albedo (linear RGB in [0, 1]) of a surface of `class` and `instance` at surface
/// coordinates `(u, v)` in metres; `height_m` is the height above the object's base (used by
/// trees and persons to tell trunk from crown, legs from head).
pub fn albedo(class: Class, instance: u32, u: f32, v: f32, height_m: f32) -> [f32; 3] {
    let salt = u64::from(instance).wrapping_mul(0x1000_0000_01B3) ^ class as u64;
    let base = class.color().map(|c| f32::from(c) / 255.0);
    // Per-instance tint so two tables differ, ±12 %.
    let tint = 0.88 + 0.24 * unit(mix64(salt));
    let base = scale(base, tint);
    let grain = value_noise(u * 40.0, v * 40.0, salt ^ 0xA5);
    let blotch = fbm(u * 3.0, v * 3.0, salt ^ 0x5A);
    match class {
        Class::Wall => {
            let c = scale(base, 0.82 + 0.22 * blotch + 0.10 * grain);
            // Posters and switch plates give a corner-rich but sparse structure.
            let cell = (((u / 1.7).floor() as i64) * 31 + ((v / 1.3).floor() as i64)) as u64;
            let h = hash3(cell, salt, 7);
            let (fu, fv) = ((u / 1.7).rem_euclid(1.0), (v / 1.3).rem_euclid(1.0));
            if unit(h) < 0.18 && (0.25..0.7).contains(&fu) && (0.3..0.75).contains(&fv) {
                let poster = [unit(mix64(h ^ 1)), unit(mix64(h ^ 2)), unit(mix64(h ^ 3))];
                lerp(poster, scale(poster, 0.5), value_noise(u * 12.0, v * 12.0, h))
            } else {
                c
            }
        }
        Class::Floor => {
            let tile = hash3((u / 0.6).floor() as i64 as u64, (v / 0.6).floor() as i64 as u64, salt);
            if grid_line(u, 0.6, 0.012) || grid_line(v, 0.6, 0.012) {
                scale(base, 0.45)
            } else {
                scale(base, 0.85 + 0.2 * unit(tile) + 0.12 * grain)
            }
        }
        Class::Ceiling => {
            if grid_line(u, 0.6, 0.01) || grid_line(v, 0.6, 0.01) {
                scale(base, 0.6)
            } else {
                scale(base, 0.92 + 0.08 * grain)
            }
        }
        Class::Pavement => {
            let row = (v / 0.5).floor();
            let shift = if (row as i64) % 2 == 0 { 0.0 } else { 0.5 };
            let slab = hash3(((u + shift) / 1.0).floor() as i64 as u64, row as i64 as u64, salt);
            if grid_line(u + shift, 1.0, 0.015) || grid_line(v, 0.5, 0.015) {
                scale(base, 0.55)
            } else {
                scale(base, 0.8 + 0.25 * unit(slab) + 0.15 * grain)
            }
        }
        Class::Grass => scale(base, 0.6 + 0.35 * grain + 0.25 * blotch),
        Class::Tree => {
            if height_m < 2.0 {
                scale([0.35, 0.24, 0.14], 0.7 + 0.5 * value_noise(u * 20.0, v * 3.0, salt))
            } else {
                scale(base, 0.55 + 0.45 * value_noise(u * 9.0, v * 9.0, salt) + 0.2 * grain)
            }
        }
        Class::Stairs | Class::Door | Class::Table | Class::Chair | Class::Shelf | Class::Cabinet => {
            // Wood: stripes along u with a wavy grain; shelves and doors get panel lines.
            let stripes = 0.5 + 0.5 * ((u * 18.0 + 3.0 * value_noise(u * 2.0, v * 6.0, salt)).sin());
            let mut c = scale(base, 0.78 + 0.18 * stripes + 0.1 * grain);
            let panel = match class {
                Class::Shelf => grid_line(v, 0.4, 0.02),
                Class::Door => grid_line(u, 0.45, 0.02) || grid_line(v, 0.7, 0.02),
                Class::Cabinet => grid_line(u, 0.5, 0.012),
                _ => false,
            };
            if panel {
                c = scale(c, 0.5);
            }
            c
        }
        Class::Sofa | Class::Bed => {
            let weave = if ((u / 0.02).floor() as i64 + (v / 0.02).floor() as i64) % 2 == 0 { 1.0 } else { 0.9 };
            scale(base, weave * (0.75 + 0.3 * blotch))
        }
        Class::Plant => {
            if height_m < 0.35 {
                [0.55, 0.3, 0.2]
            } else {
                scale(base, 0.5 + 0.6 * value_noise(u * 15.0, v * 15.0, salt))
            }
        }
        Class::Window => {
            let reflection = 0.7 + 0.3 * value_noise(u * 0.8, v * 0.8, salt);
            scale(base, reflection)
        }
        Class::Roof => scale(base, 0.7 + 0.3 * grain + 0.15 * blotch),
        Class::Person => {
            let clothes = [unit(mix64(salt ^ 11)), unit(mix64(salt ^ 12)), unit(mix64(salt ^ 13))];
            if height_m > 1.5 {
                [0.8, 0.62, 0.5]
            } else if height_m < 0.85 {
                scale([0.2, 0.22, 0.35], 0.8 + 0.2 * grain)
            } else {
                scale(lerp(clothes, base, 0.3), 0.8 + 0.2 * grain)
            }
        }
        Class::Pet => scale(base, 0.7 + 0.4 * value_noise(u * 25.0, v * 25.0, salt)),
        Class::Sky => base,
    }
}

/// Sky color for a world-frame ray direction (z up): a gradient with faint clouds.
pub fn sky(dir: [f32; 3]) -> [f32; 3] {
    let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt().max(1e-6);
    let up = (dir[2] / n).clamp(-1.0, 1.0);
    let horizon = [0.78, 0.85, 0.93];
    let zenith = [0.35, 0.55, 0.85];
    let c = lerp(horizon, zenith, up.max(0.0).sqrt());
    let cloud = value_noise(dir[0] / n * 6.0, dir[1] / n * 6.0, 99);
    lerp(c, [0.95, 0.95, 0.97], ((cloud - 0.6) * 2.0).clamp(0.0, 1.0) * up.max(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_varies() {
        let mut min = f32::MAX;
        let mut max = f32::MIN;
        for i in 0..1000 {
            let v = value_noise(i as f32 * 0.37, i as f32 * 0.11, 3);
            min = min.min(v);
            max = max.max(v);
        }
        assert!(min >= 0.0 && max < 1.0 && max - min > 0.5, "{min} {max}");
        let g: Vec<f32> = (0..4000).map(|i| gaussian(mix64(i))).collect();
        let mean = g.iter().sum::<f32>() / g.len() as f32;
        let var = g.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / g.len() as f32;
        assert!(mean.abs() < 0.06 && (var - 1.0).abs() < 0.1, "{mean} {var}");
    }

    #[test]
    fn every_class_has_a_finite_albedo() {
        for c in Class::ALL {
            for (u, v) in [(0.0, 0.0), (1.3, 2.7), (-4.1, 0.2)] {
                let a = albedo(c, 3, u, v, 1.0);
                assert!(a.iter().all(|x| x.is_finite() && *x >= 0.0 && *x <= 1.5), "{c:?} {a:?}");
            }
        }
    }
}
