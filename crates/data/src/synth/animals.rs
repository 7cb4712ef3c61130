//! The dynamic objects: fish (in schools), turtles, jellyfish and divers, each a small articulated
//! set of Gaussians posed at any (fractional) frame time, and the orbit trajectories they follow.
//! Their class names are what the dynamic-class maps index (prompt training: "fish", "turtle"...).

use super::build::{
    add, fibonacci_sphere, frame_from_x, mix, normalize, rotate, rotate_frame, scale, sub, tint,
    Builder, Frame3, V3,
};
use super::scene::Terrain;
use serde::{Deserialize, Serialize};

/// Dynamic object classes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Class {
    Fish,
    Turtle,
    Jellyfish,
    Diver,
}

impl Class {
    /// The name written to `sequence.json` (and used as a text prompt).
    pub fn name(self) -> &'static str {
        match self {
            Class::Fish => "fish",
            Class::Turtle => "turtle",
            Class::Jellyfish => "jellyfish",
            Class::Diver => "diver",
        }
    }
}

/// A closed path around `centre`: angle `theta0 + omega f`, radius `r0 + ra sin(rf f + phase)`,
/// height above the seabed `z0 + za sin(zf f + phase)`.
#[derive(Clone, Debug)]
pub struct Orbit {
    pub centre: [f64; 2],
    pub theta0: f64,
    pub omega: f64,
    pub r0: f64,
    pub ra: f64,
    pub rf: f64,
    pub z0: f64,
    pub za: f64,
    pub zf: f64,
    pub phase: f64,
}

impl Orbit {
    /// Position at frame time `f`.
    pub fn at(&self, f: f64, t: &Terrain) -> V3 {
        let th = self.theta0 + self.omega * f;
        let r = self.r0 + self.ra * (self.rf * f + self.phase).sin();
        let x = self.centre[0] + r * th.cos();
        let y = self.centre[1] + r * th.sin();
        let z = t.height(x, y) + self.z0 + self.za * (self.zf * f + 1.7 * self.phase).sin();
        [x, y, z]
    }
    /// Unit direction of motion at `f` (horizontal component dominates).
    pub fn heading(&self, f: f64, t: &Terrain) -> V3 {
        let d = sub(self.at(f + 0.05, t), self.at(f - 0.05, t));
        normalize([d[0], d[1], d[2] * 0.3])
    }
}

/// Looks of one species of fish.
#[derive(Clone, Debug)]
pub struct FishLook {
    pub length: f64,
    pub back: V3,
    pub belly: V3,
    /// Vertical stripes of this colour (reef fish), if any.
    pub stripe: Option<V3>,
}

/// One dynamic object.
#[derive(Clone, Debug)]
pub enum Animal {
    /// A school: members at fixed offsets (in the school's heading frame) around the orbit.
    School {
        path: Orbit,
        look: FishLook,
        offsets: Vec<V3>,
        phases: Vec<f64>,
    },
    Turtle {
        path: Orbit,
        size: f64,
    },
    Jellyfish {
        path: Orbit,
        radius: f64,
        phase: f64,
    },
    Diver {
        path: Orbit,
    },
}

impl Animal {
    /// Its class.
    pub fn class(&self) -> Class {
        match self {
            Animal::School { .. } => Class::Fish,
            Animal::Turtle { .. } => Class::Turtle,
            Animal::Jellyfish { .. } => Class::Jellyfish,
            Animal::Diver { .. } => Class::Diver,
        }
    }

    /// Appends the object's Gaussians posed at frame time `f`.
    pub fn emit(&self, f: f64, t: &Terrain, b: &mut Builder) {
        match self {
            Animal::School {
                path,
                look,
                offsets,
                phases,
            } => {
                let c = path.at(f, t);
                let frame = frame_from_x(path.heading(f, t));
                for (o, &ph) in offsets.iter().zip(phases) {
                    let wob = [
                        0.04 * (0.31 * f + ph).sin(),
                        0.06 * (0.23 * f + 2.0 * ph).sin(),
                        0.04 * (0.19 * f + 3.0 * ph).sin(),
                    ];
                    let p = add(c, rotate(&frame, add(*o, wob)));
                    let yaw = 0.15 * (0.27 * f + ph).sin();
                    let fr = rotate_frame(&frame, frame[2], yaw);
                    fish(b, p, &fr, look, 1.6 * f + ph);
                }
            }
            Animal::Turtle { path, size } => {
                let p = path.at(f, t);
                let fr = frame_from_x(path.heading(f, t));
                turtle(b, p, &fr, *size, 0.35 * f);
            }
            Animal::Jellyfish {
                path,
                radius,
                phase,
            } => {
                let p = path.at(f, t);
                jellyfish(b, p, *radius, 0.5 * f + phase);
            }
            Animal::Diver { path } => {
                let p = path.at(f, t);
                let fr = frame_from_x(path.heading(f, t));
                diver(b, p, &fr, 0.6 * f);
            }
        }
    }
}

/// Local (x forward, y left, z up) point of a body frame placed at `p`.
fn at(p: V3, fr: &Frame3, local: V3) -> V3 {
    add(p, rotate(fr, local))
}

/// A fish: a tapered body of paired Gaussians (dark back, light belly), an eye and a wagging tail.
fn fish(b: &mut Builder, p: V3, fr: &Frame3, look: &FishLook, phase: f64) {
    let l = look.length;
    let h = l * 0.32;
    let stations = 10;
    let bend = 0.25 * phase.sin();
    for s in 0..stations {
        let u = s as f64 / (stations - 1) as f64; // 0 = tail end, 1 = nose
        let x = (u - 0.45) * l;
        let prof = (1.0 - (2.0 * u - 1.1).powi(2)).max(0.05).powf(0.7);
        let r = 0.5 * h * prof;
        // The rear half swings with the tail.
        let swing = (1.0 - u).powi(2) * bend * l * 0.3;
        let mut c_back = look.back;
        let mut c_belly = look.belly;
        if let Some(st) = look.stripe {
            if ((u * 5.0).fract() - 0.5).abs() < 0.17 {
                c_back = st;
                c_belly = mix(look.belly, st, 0.6);
            }
        }
        for (dz, c) in [(0.3, c_back), (-0.3, c_belly)] {
            b.push(
                at(p, fr, [x, swing, dz * r]),
                [l / 13.0, r * 0.42, r * 0.55],
                fr,
                0.96,
                c,
            );
        }
    }
    // Eye.
    for side in [-1.0, 1.0] {
        b.push(
            at(p, fr, [0.38 * l, side * 0.09 * h, 0.1 * h]),
            [0.018 * l, 0.01 * l, 0.018 * l],
            fr,
            0.98,
            [0.05, 0.05, 0.06],
        );
    }
    // Tail fin: two flat lobes, rotated about the body's vertical axis by the wag.
    let wag = 0.45 * phase.sin();
    let tf = rotate_frame(fr, fr[2], wag);
    let root = at(p, fr, [-0.47 * l, bend * l * 0.3, 0.0]);
    for dz in [0.35, -0.35] {
        let lobe = add(root, rotate(&tf, [-0.09 * l, 0.0, dz * h * 0.8]));
        b.push(
            lobe,
            [0.1 * l, 0.012 * l, 0.22 * h],
            &tf,
            0.9,
            tint(look.back, 0.9),
        );
    }
}

/// A sea turtle: a domed shell, a head and four flapping flippers.
fn turtle(b: &mut Builder, p: V3, fr: &Frame3, size: f64, phase: f64) {
    let radii = [0.5 * size, 0.4 * size, 0.14 * size];
    let shell = [0.42, 0.36, 0.20];
    let plate = [0.30, 0.24, 0.13];
    for d in fibonacci_sphere(260) {
        let local = [
            d[0] * radii[0],
            d[1] * radii[1],
            d[2] * radii[2] * if d[2] > 0.0 { 1.6 } else { 0.7 },
        ];
        let pattern = ((d[0] * 7.0).sin() * (d[1] * 7.0).sin()).abs();
        let c = if d[2] < 0.0 {
            [0.75, 0.70, 0.50]
        } else {
            mix(shell, plate, pattern)
        };
        let nl = normalize(local);
        let f = super::build::frame_from_z(rotate(fr, nl), fr[2]);
        b.push(
            at(p, fr, local),
            [0.05 * size, 0.05 * size, 0.015 * size],
            &f,
            0.97,
            c,
        );
    }
    let skin = [0.55, 0.55, 0.40];
    b.push(
        at(p, fr, [0.62 * size, 0.0, 0.02 * size]),
        [0.11 * size, 0.08 * size, 0.07 * size],
        fr,
        0.97,
        skin,
    );
    let flap = 0.6 * phase.sin();
    for (x, side, len) in [
        (0.25, 1.0, 0.45),
        (0.25, -1.0, 0.45),
        (-0.35, 1.0, 0.2),
        (-0.35, -1.0, 0.2),
    ] {
        let ff = rotate_frame(fr, fr[0], side * flap);
        let root = at(p, fr, [x * size, side * 0.35 * size, 0.0]);
        let tip = add(
            root,
            rotate(&ff, [-0.2 * len * size, side * len * size, 0.0]),
        );
        let mid = scale(add(root, tip), 0.5);
        b.push(
            mid,
            [0.12 * size, 0.5 * len * size, 0.02 * size],
            &ff,
            0.96,
            skin,
        );
    }
}

/// A jellyfish: a translucent pulsing bell and swaying tentacles.
fn jellyfish(b: &mut Builder, p: V3, radius: f64, phase: f64) {
    let pulse = 1.0 + 0.15 * phase.sin();
    let bell = [0.86, 0.72, 0.92];
    let id: Frame3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for d in fibonacci_sphere(140) {
        if d[2] < -0.15 {
            continue;
        }
        let local = [
            d[0] * radius * pulse,
            d[1] * radius * pulse,
            d[2] * radius * 0.8 / pulse,
        ];
        let f = super::build::frame_from_z(d, [0.0, 0.0, 1.0]);
        b.push(
            add(p, local),
            [0.09 * radius, 0.09 * radius, 0.03 * radius],
            &f,
            0.75,
            tint(bell, 0.9 + 0.1 * d[2]),
        );
    }
    for k in 0..8 {
        let a = std::f64::consts::TAU * k as f64 / 8.0;
        let root = add(
            p,
            [
                0.8 * radius * pulse * a.cos(),
                0.8 * radius * pulse * a.sin(),
                -0.1 * radius,
            ],
        );
        for s in 0..14 {
            let z = -(s as f64 + 1.0) * 0.12 * radius;
            let sway = 0.25
                * radius
                * (phase * 0.7 + s as f64 * 0.35 + k as f64).sin()
                * (s as f64 / 14.0);
            b.push(
                add(root, [sway * a.cos(), sway * a.sin(), z]),
                [0.03 * radius, 0.03 * radius, 0.07 * radius],
                &id,
                0.7,
                [0.92, 0.85, 0.95],
            );
        }
    }
}

/// A scuba diver swimming horizontally: torso, head, tank, kicking legs with fins.
fn diver(b: &mut Builder, p: V3, fr: &Frame3, phase: f64) {
    let suit = [0.08, 0.08, 0.10];
    let tank = [0.95, 0.80, 0.15];
    for s in 0..6 {
        let x = 0.3 - s as f64 * 0.12;
        b.push(at(p, fr, [x, 0.0, 0.0]), [0.09, 0.17, 0.11], fr, 0.98, suit);
    }
    b.push(
        at(p, fr, [0.52, 0.0, 0.03]),
        [0.1, 0.09, 0.1],
        fr,
        0.98,
        suit,
    );
    b.push(
        at(p, fr, [0.6, 0.0, 0.02]),
        [0.02, 0.07, 0.04],
        fr,
        0.98,
        [0.7, 0.8, 0.9],
    );
    for s in 0..4 {
        b.push(
            at(p, fr, [0.25 - s as f64 * 0.13, 0.0, 0.16]),
            [0.08, 0.08, 0.08],
            fr,
            0.98,
            tank,
        );
    }
    for side in [-1.0, 1.0] {
        let kick = 0.35
            * (phase
                + if side > 0.0 {
                    0.0
                } else {
                    std::f64::consts::PI
                })
            .sin();
        let lf = rotate_frame(fr, fr[1], kick);
        let hip = at(p, fr, [-0.4, side * 0.1, 0.0]);
        for s in 0..5 {
            let q = add(hip, rotate(&lf, [-(s as f64 + 0.5) * 0.11, 0.0, 0.0]));
            b.push(q, [0.07, 0.06, 0.06], &lf, 0.98, suit);
        }
        let fin = add(hip, rotate(&lf, [-0.72, 0.0, 0.0]));
        b.push(fin, [0.14, 0.08, 0.012], &lf, 0.95, [0.1, 0.2, 0.6]);
    }
}
