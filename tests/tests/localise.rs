//! The 3D fruit estimators against independent references: the histogram filter against a
//! NumPy implementation of Algorithm 1 written from the thesis, the bounding-box camera
//! against a densely sampled sphere, and the simulated experiments against the thesis'
//! claims (noise-free error under 1 cm, ghosts handled with six fruits and three views, the
//! ensemble no worse than the better estimator, every BVE constraint respected).

use rand::SeedableRng;
use std::path::PathBuf;
use trellis_perception::localise::camera::Pose;
use trellis_perception::localise::histogram::{Grid, HistogramFilter, Kernel};
use trellis_perception::localise::observation::{self, LocalizeOptions, Method, Observation};
use trellis_perception::localise::sim::{self, SimMethod, SimOptions, World};
use trellis_perception::localise::{Vec3, bve};
use trellis_tests::{python, read_npy, repo_root};

fn world(name: &str) -> World {
    let text = std::fs::read_to_string(repo_root().join("models/worlds").join(name)).unwrap();
    World::parse(&text).unwrap()
}

fn obs_path() -> PathBuf {
    repo_root().join("models/worlds/six_spheres_obs.json")
}

fn opts(method: SimMethod, runs: usize, reject_ghosts: bool) -> SimOptions {
    SimOptions {
        method,
        runs,
        seed: 0,
        reject_ghosts,
        initial_error: None,
    }
}

#[test]
fn histogram_filter_matches_the_numpy_reference() {
    let text = std::fs::read_to_string(obs_path()).unwrap();
    let obs = Observation::parse(&text).unwrap();
    let (min, max, res) = ([0.75, -0.3, 0.25], [1.25, 0.3, 0.75], 0.01);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("mv3d_numpy");
    std::fs::create_dir_all(&dir).unwrap();
    for (kernel, name, sigma) in [
        (Kernel::Square, "square", 0.5),
        (Kernel::Gaussian { sigma: 0.5 }, "gaussian", 0.5),
        (Kernel::Gaussian { sigma: 1.0 / 3.0 }, "gaussian", 1.0 / 3.0),
    ] {
        let out = dir.join(format!("{name}_{sigma:.3}.npy"));
        let status = std::process::Command::new(python())
            .arg(repo_root().join("bench/mv3d_numpy.py"))
            .args([
                obs_path().to_str().unwrap(),
                "0.75,-0.3,0.25",
                "1.25,0.3,0.75",
                "0.01",
                name,
            ])
            .arg(sigma.to_string())
            .arg(&out)
            .status()
            .unwrap();
        assert!(status.success());
        let want = read_npy(&out).to_f64_vec();

        let grid = Grid::axis_aligned(min, max, res).unwrap();
        assert_eq!(grid.len(), want.len());
        let mut f = HistogramFilter::new(grid, kernel).unwrap();
        for v in &obs.views {
            f.update(&obs.intrinsics, &v.pose, &v.boxes);
        }
        let got = f.probabilities();
        // f32 against f64: cells on a box edge may fall either side (square kernel)
        let mut flips = 0;
        let mut worst: f64 = 0.0;
        for (g, w) in got.iter().zip(&want) {
            let d = (*g as f64 - w).abs();
            if d > 1e-3 {
                flips += 1;
            } else {
                worst = worst.max(d);
            }
        }
        assert!(
            flips * 2000 <= want.len(),
            "{name} σ={sigma}: {flips} cells disagree"
        );
        assert!(worst < 2e-5, "{name} σ={sigma}: worst difference {worst}");
        let mass: f64 = want.iter().sum();
        assert!(
            mass > 10.0,
            "the reference state is not trivial: mass {mass}"
        );
    }
}

#[test]
fn sphere_boxes_bound_the_sampled_silhouette() {
    let w = world("six_spheres.json");
    let k = &w.intrinsics;
    for pose in &w.views {
        for f in &w.fruits {
            let b = sim::sphere_box(k, pose, &f.centre, f.radius).expect("visible");
            let (mut lo_u, mut lo_v, mut hi_u, mut hi_v) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            let n = 400;
            for i in 0..n {
                for j in 0..n {
                    let th = std::f64::consts::PI * (i as f64 + 0.5) / n as f64;
                    let ph = 2.0 * std::f64::consts::PI * j as f64 / n as f64;
                    let p = f.centre
                        + Vec3::new(th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()) * f.radius;
                    let (u, v) =
                        trellis_perception::localise::camera::project(k, pose, &p).unwrap();
                    lo_u = lo_u.min(u);
                    hi_u = hi_u.max(u);
                    lo_v = lo_v.min(v);
                    hi_v = hi_v.max(v);
                }
            }
            // every sample inside, and the extreme samples within a sampling step of the edge
            for (edge, sample) in [(b[0], lo_u), (b[1], lo_v), (b[2], hi_u), (b[3], hi_v)] {
                assert!(
                    (edge - sample).abs() < 0.05,
                    "box {b:?} vs samples {lo_u} {lo_v} {hi_u} {hi_v}"
                );
            }
            assert!(
                b[0] <= lo_u + 1e-9
                    && b[1] <= lo_v + 1e-9
                    && b[2] >= hi_u - 1e-9
                    && b[3] >= hi_v - 1e-9
            );
        }
    }
}

#[test]
fn noise_free_error_is_below_one_centimetre() {
    let mut w = world("six_spheres.json");
    for kernel in [Kernel::Square, Kernel::Gaussian { sigma: 0.5 }] {
        w.kernel = kernel;
        let r = sim::simulate(&w, &opts(SimMethod::Histogram, 1, true), &mut |_| {}).unwrap();
        let m = r.histogram.unwrap();
        assert_eq!((m.matched, m.lost, m.spurious), (6, 0, 0), "{kernel:?}");
        assert!(m.euclidean < 0.01 && m.mae < 0.01, "{kernel:?}: {m:?}");
        assert!(m.max_euclidean < 0.015, "{kernel:?}: {m:?}");
    }
}

#[test]
fn ghosts_are_found_and_discarded() {
    // six fruits, three views: crossing cones leave ghost blobs that plain k-means takes
    let w = world("six_spheres.json");
    let plain = sim::simulate(&w, &opts(SimMethod::Histogram, 1, false), &mut |_| {}).unwrap();
    let ours = sim::simulate(&w, &opts(SimMethod::Histogram, 1, true), &mut |_| {}).unwrap();
    let (p, o) = (plain.histogram.unwrap(), ours.histogram.unwrap());
    assert!(
        p.euclidean > 0.03,
        "the scene must have ghosts for this test to mean anything: {p:?}"
    );
    assert!(ours.rejected_blobs >= 1);
    assert!(o.euclidean < 0.01, "{o:?}");
}

#[test]
fn noisy_simulation_keeps_the_thesis_accuracy() {
    let w = world("six_spheres_noisy.json");
    let r = sim::simulate(&w, &opts(SimMethod::Histogram, 20, true), &mut |_| {}).unwrap();
    let m = r.histogram.unwrap();
    assert!(m.mae < 0.01, "{m:?}");
    assert_eq!(m.spurious, 0, "never invents a fruit");
    assert!(
        m.lost <= 12,
        "a fruit is lost only when a detection drops: {m:?}"
    );
}

#[test]
fn ensemble_is_no_worse_than_the_better_estimator() {
    let w = world("six_spheres_ensemble.json");
    let r = sim::simulate(&w, &opts(SimMethod::Ensemble, 10, true), &mut |_| {}).unwrap();
    let (h, e, f, fc) = (
        r.histogram.unwrap(),
        r.ekf.unwrap(),
        r.ensemble.unwrap(),
        r.ensemble_common.unwrap(),
    );
    // like for like: the fruits the histogram filter located
    assert!(
        fc.euclidean <= h.euclidean.min(e.euclidean),
        "{fc:?} vs {h:?} / {e:?}"
    );
    assert!(fc.rmse <= h.rmse.min(e.rmse), "{fc:?} vs {h:?} / {e:?}");
    // and over every fruit: none lost, and better than the EKF alone
    assert_eq!(f.lost, 0);
    assert!(f.euclidean < e.euclidean);
}

#[test]
fn bve_paths_respect_every_constraint() {
    let w = world("bve_single.json");
    let fruit = w.fruits[0];
    for n in 1..=10 {
        let mut w = w.clone();
        w.set_experiment(&format!("E2.{n}")).unwrap();
        let s = w.bve.as_ref().unwrap();
        let cs = s.bve.constraints;
        let mut total = 0.0;
        let runs = 10;
        for seed in 0..runs {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let run = sim::run_bve(s, &fruit, 0.1, &mut rng);
            assert_eq!(run.path.len(), s.iterations + 1);
            total += (run.estimate - fruit.centre).norm();
            for pair in run.path.windows(2) {
                let c = pair[1];
                assert!(
                    (c - pair[0]).norm() <= 0.02 + 1e-5,
                    "E2.{n}: step {}",
                    (c - pair[0]).norm()
                );
                if let Some((m, r)) = cs.workspace {
                    assert!((c - m).norm() <= r + 1e-5, "E2.{n}: outside the workspace");
                }
                if let Some(kin) = cs.kinematics {
                    assert!(c.z >= kin.min_height - 1e-5);
                }
            }
        }
        let mean = total / runs as f64;
        assert!(
            mean < 0.1,
            "E2.{n}: the estimate must improve on the 10 cm start on average, got {mean}"
        );
    }
}

#[test]
fn bve_losses_agree_with_their_definitions() {
    // eq. 4.29 = 1/λ_min(P) and eq. 4.28 = −ln det P on a generic P
    let cam = trellis_perception::localise::Mat3::from_diagonal(&Vec3::new(0.0025, 1e-4, 2e-4));
    let k = Vec3::new(1.0, 0.2, 0.5);
    let so = bve::observation_cov(&cam, &k, &Vec3::new(0.0, 0.0, 0.5));
    let su = bve::fused_cov(&so, &cam, &k, &Vec3::new(0.5, 0.9, 0.6));
    let eig = su.symmetric_eigen().eigenvalues;
    let p = su.try_inverse().unwrap();
    let lam = bve::sym3_eigenvalues(&p);
    assert!((1.0 / lam[0] - eig.max()).abs() < 1e-12 * eig.max());
    assert!((p.determinant().ln() + su.determinant().ln()).abs() < 1e-9);
}

#[test]
fn localize_methods_recover_the_fruits() {
    let text = std::fs::read_to_string(obs_path()).unwrap();
    let obs = Observation::parse(&text).unwrap();
    let truth: Vec<Vec3> = world("six_spheres.json")
        .fruits
        .iter()
        .map(|f| f.centre)
        .collect();
    for method in [Method::Histogram, Method::Ekf, Method::Ensemble] {
        let out = observation::localize(
            &obs,
            &LocalizeOptions {
                method,
                ..Default::default()
            },
        )
        .unwrap();
        let mut e = sim::Errors::default();
        e.add(
            &truth,
            &out.objects.iter().map(|o| o.position).collect::<Vec<_>>(),
        );
        let m = e.metrics();
        assert_eq!((m.matched, m.lost, m.spurious), (6, 0, 0), "{method:?}");
        assert!(
            m.euclidean < 0.01 && m.max_euclidean < 0.015,
            "{method:?}: {m:?}"
        );
    }
}

#[test]
fn default_domain_follows_the_first_camera() {
    // a tilted first view: the grid axes are the camera body axes
    let pose = Pose::look_at(Vec3::new(0.0, 0.0, 0.5), Vec3::new(1.0, 0.5, 0.0));
    let g = Grid::default_domain(&pose, 0.3, 0.05).unwrap();
    let ahead = pose.position + (Vec3::new(1.0, 0.5, 0.0) - pose.position).normalize() * 0.3;
    // the cell containing a point on the optical axis 0.3 m ahead exists and is mid-grid
    let local = g.axes.transpose() * (ahead - g.origin) / g.resolution;
    assert!(
        (local.x - 6.0).abs() < 1e-9
            && (local.y - 6.0).abs() < 1e-9
            && (local.z - 6.0).abs() < 1e-9,
        "{local:?}"
    );
}

/// Runs a Python script of the repository on `args` and parses its JSON output.
fn run_script(script: &str, args: &[&PathBuf]) -> serde_json::Value {
    let out = std::process::Command::new(python())
        .arg(repo_root().join(script))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn ghost_handling_matches_the_numpy_peer() {
    // bench/localize_numpy.py does the whole call the NumPy/SciPy way (MINPACK's
    // Levenberg-Marquardt, scipy.ndimage blobs): same fruits, to a tenth of a millimetre
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("localize_numpy");
    std::fs::create_dir_all(&dir).unwrap();
    for name in ["wall.json", "truss.json"] {
        let w = world(name);
        let text = sim::observation_json(&w, 0).to_string();
        let file = dir.join(name);
        std::fs::write(&file, &text).unwrap();
        let obs = Observation::parse(&text).unwrap();
        let mine = observation::localize(&obs, &LocalizeOptions::default()).unwrap();
        let peer = run_script("bench/localize_numpy.py", &[&file]);
        let theirs: Vec<Vec3> = peer["objects"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| {
                let v: Vec<f64> = serde_json::from_value(o.clone()).unwrap();
                Vec3::new(v[0], v[1], v[2])
            })
            .collect();
        assert!(
            mine.objects.len() >= 8,
            "{name}: {} fruits",
            mine.objects.len()
        );
        assert_eq!(mine.objects.len(), theirs.len(), "{name}");
        for o in &mine.objects {
            let d = theirs
                .iter()
                .map(|t| (t - o.position).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(
                d < 1e-4,
                "{name}: fruit at {:?} is {d} m from the peer's",
                o.position
            );
        }
    }
}

#[test]
fn occluded_boxes_match_an_independent_whole_image_renderer() {
    // NumPy casts every pixel's ray against every fruit and leaf and keeps the nearest; the
    // simulator rasterises each fruit in its own box with analytic edges where nothing hides
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("occlusion_reference");
    std::fs::create_dir_all(&dir).unwrap();
    let (mut truncated, mut hidden, mut compared) = (0, 0, 0);
    for (name, seed) in [
        ("truss.json", 1u64),
        ("truss.json", 2),
        ("bunch.json", 1),
        ("wall.json", 1),
    ] {
        let w = world(name);
        let spec = w.scene.unwrap();
        let mut rng = sim::run_rng(seed, 0);
        let scene = sim::draw_scene(&w, &spec, &mut rng);
        let (dets, _) = sim::observe_scene(&w, &scene, &mut rng);
        let obs_file = dir.join(format!("{name}_{seed}_obs.json"));
        let scene_file = dir.join(format!("{name}_{seed}_scene.json"));
        std::fs::write(&obs_file, sim::observation_json(&w, seed).to_string()).unwrap();
        std::fs::write(&scene_file, sim::scene_json(&w, seed).to_string()).unwrap();
        let reference: Vec<std::collections::BTreeMap<String, serde_json::Value>> =
            serde_json::from_value(run_script(
                "tests/python/occlusion_reference.py",
                &[&obs_file, &scene_file],
            ))
            .unwrap();
        for (v, (mine, theirs)) in dets.iter().zip(&reference).enumerate() {
            for (key, r) in theirs {
                let fruit: usize = key.parse().unwrap();
                let vis = r["visible"].as_f64().unwrap();
                let got = mine.iter().find(|d| d.fruit == fruit);
                // the detector's threshold: at its edge either answer is right
                if (vis - w.render.min_visible).abs() < 0.02 {
                    continue;
                }
                match got {
                    None => {
                        assert!(
                            vis < w.render.min_visible,
                            "{name} view {v} fruit {fruit}: missed, {vis} visible"
                        );
                        hidden += 1;
                    }
                    Some(d) => {
                        compared += 1;
                        assert!(
                            (d.visible - vis).abs() < 0.02,
                            "{name} view {v} fruit {fruit}: visible {} vs {vis}",
                            d.visible
                        );
                        let rb: Vec<f64> = r["bbox"]
                            .as_array()
                            .unwrap()
                            .iter()
                            .map(|x| x.as_f64().unwrap())
                            .collect();
                        for s in 0..4 {
                            assert!(
                                (d.bbox[s] - rb[s]).abs() <= 1.5,
                                "{name} view {v} fruit {fruit}: {:?} vs {rb:?}",
                                d.bbox
                            );
                        }
                        truncated += d.truncated as usize;
                    }
                }
            }
            // nothing detected that the reference does not see
            for d in mine {
                assert!(
                    theirs.contains_key(&d.fruit.to_string()),
                    "{name} view {v}: fruit {} is invisible",
                    d.fruit
                );
            }
        }
    }
    assert!(
        compared > 100 && truncated > 20 && hidden > 0,
        "{compared} boxes, {truncated} truncated, {hidden} hidden"
    );
}

/// A world of fixed fruits seen from views on an arc around `centre`, noise-free.
fn arc_world(fruits: &[([f64; 3], f64)], centre: [f64; 3], distance: f64, views: usize) -> World {
    let views: Vec<serde_json::Value> = (0..views)
        .map(|i| {
            let az = (-40.0 + 80.0 * i as f64 / (views - 1) as f64).to_radians();
            let el = if i % 2 == 0 { 0.15 } else { -0.1 };
            let p = [
                centre[0] - distance * az.cos(),
                centre[1] + distance * az.sin(),
                centre[2] + distance * el,
            ];
            serde_json::json!({"position": p, "look_at": centre})
        })
        .collect();
    let fruits: Vec<serde_json::Value> = fruits
        .iter()
        .map(|(c, r)| serde_json::json!({"centre": c, "radius": r}))
        .collect();
    let half = 0.25;
    let text = serde_json::json!({
        "camera": {"width": 640, "height": 480, "hfov_deg": 69.0},
        "fruits": fruits,
        "views": views,
        "grid": {"min": [centre[0] - half, centre[1] - half, centre[2] - half],
                 "max": [centre[0] + half, centre[1] + half, centre[2] + half], "resolution": 0.01},
        "noise": {"min_visible": 0.15},
        "filter": {"centre": "fit"}
    });
    World::parse(&text.to_string()).unwrap()
}

#[test]
fn mixed_sizes_and_tight_groups_keep_every_fruit() {
    // the two scenes a new user reported: a short arc of 2.5 cm and 5 cm fruits (one of
    // three lost to the implied-diameter test), and six equal spheres touching (five lost)
    let arc = arc_world(
        &[
            ([0.70, -0.09, 0.50], 0.025),
            ([0.72, 0.0, 0.52], 0.05),
            ([0.70, 0.09, 0.50], 0.025),
        ],
        [0.7, 0.0, 0.5],
        0.5,
        4,
    );
    let mut group = Vec::new();
    for i in 0..3 {
        for j in 0..2 {
            group.push((
                [
                    0.7 + 0.01 * j as f64,
                    -0.06 + 0.06 * i as f64,
                    0.47 + 0.06 * j as f64,
                ],
                0.03,
            ));
        }
    }
    let group = arc_world(&group, [0.7, 0.0, 0.5], 0.5, 6);
    for (name, w) in [("arc", &arc), ("group", &group)] {
        let r = sim::simulate(w, &opts(SimMethod::Histogram, 1, true), &mut |_| {}).unwrap();
        let m = r.histogram.unwrap();
        assert_eq!((m.lost, m.spurious), (0, 0), "{name}: {m:?}");
        assert!(m.max_euclidean < 0.003, "{name}: {m:?}");
        // and the thesis' k-means does lose some, so the scenes test what they claim to
        let plain = sim::simulate(w, &opts(SimMethod::Histogram, 1, false), &mut |_| {}).unwrap();
        let p = plain.histogram.unwrap();
        assert!(
            p.lost + p.spurious > 0 || p.max_euclidean > 0.01,
            "{name}: {p:?}"
        );
    }
}

#[test]
fn presets_find_the_fruits_of_generated_scenes() {
    // regression floors at the measured figures (book: localisation, generated scenes);
    // the thesis' k-means on the same scenes for contrast. The cover alone loses two berries
    // of the third bunch and keeps four ghosts; render and compare finds them and drops the
    // ghosts
    for (name, floor, spurious_per_run) in [
        ("truss.json", 1.0, 0.5),
        ("wall.json", 1.0, 0.5),
        ("bunch.json", 1.0, 0.5),
    ] {
        let w = world(name);
        let runs = if name == "bunch.json" { 6 } else { 15 };
        let r = sim::simulate(&w, &opts(SimMethod::Histogram, runs, true), &mut |_| {}).unwrap();
        let m = r.histogram.unwrap();
        assert!(m.findable > 50, "{name}: {m:?}");
        assert!(
            m.recall >= floor,
            "{name}: recall {} < {floor}: {m:?}",
            m.recall
        );
        assert!(m.euclidean < 0.002, "{name}: {m:?}");
        assert!(
            (m.spurious as f64) <= spurious_per_run * runs as f64,
            "{name}: {m:?}"
        );
        let plain =
            sim::simulate(&w, &opts(SimMethod::Histogram, runs, false), &mut |_| {}).unwrap();
        let p = plain.histogram.unwrap();
        assert!(
            p.recall < m.recall - 0.15,
            "{name}: k-means {} vs {}",
            p.recall,
            m.recall
        );
    }
}

#[test]
fn a_truncated_box_bounds_only_the_visible_side() {
    // one fruit, four views; a leaf hides its right half in two of them. Read as whole,
    // those boxes pull the fit off; marked truncated they only bound it
    use trellis_perception::localise::scene::{Fruit, Leaf, RenderOptions, render};
    let w = arc_world(&[([0.7, 0.0, 0.5], 0.04)], [0.7, 0.0, 0.5], 0.5, 4);
    let fruit = Fruit {
        centre: Vec3::new(0.7, 0.0, 0.5),
        radius: 0.04,
    };
    let ropts = RenderOptions {
        occlusion: true,
        min_visible: 0.1,
    };
    let mut views = Vec::new();
    for (i, pose) in w.views.iter().enumerate() {
        let leaves: Vec<Leaf> = if i % 2 == 1 {
            // between camera and fruit, offset to the camera's right
            let (m, _) = pose.world_to_optical();
            let right = m.transpose() * Vec3::x();
            let toward = (pose.position - fruit.centre).normalize();
            vec![Leaf {
                centre: fruit.centre + toward * 0.1 + right * 0.045,
                normal: toward,
                radius: 0.04,
            }]
        } else {
            vec![]
        };
        let d = render(&w.intrinsics, pose, &[fruit], &leaves, &ropts);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].truncated, i % 2 == 1);
        views.push(observation::View {
            pose: *pose,
            boxes: vec![d[0].bbox],
            truncated: vec![d[0].truncated],
        });
    }
    let mut obs = Observation {
        intrinsics: w.intrinsics,
        views,
        grid: None,
        objects: None,
    };
    let run = |obs: &Observation| {
        let out = observation::localize_on(
            obs,
            Some(w.grid.clone()),
            &LocalizeOptions {
                min_views: 2,
                ..Default::default()
            },
        )
        .unwrap();
        out.objects
            .iter()
            .map(|o| (o.position - fruit.centre).norm())
            .fold(f64::INFINITY, f64::min)
    };
    let marked = run(&obs);
    for v in &mut obs.views {
        v.truncated = vec![false];
    }
    let unmarked = run(&obs);
    assert!(marked < 0.001, "marked truncated: {marked}");
    assert!(
        unmarked > 3.0 * marked.max(0.0005),
        "unmarked {unmarked} vs marked {marked}"
    );
}

#[test]
fn an_edge_no_detection_meets_may_still_be_cut() {
    // as above, with a second fruit touching the first on its left: in the views where the
    // leaf hides the first fruit's right half, its truncated box meets a detection on the
    // left only. The right edge looks exact but the leaf cut it; read as exact it pulls
    // the fit off, read as soft (the silhouette may reach beyond it) it only bounds it
    use trellis_perception::localise::scene::{Fruit, Leaf, RenderOptions, render};
    let fruits = [
        Fruit {
            centre: Vec3::new(0.7, 0.0, 0.5),
            radius: 0.04,
        },
        Fruit {
            centre: Vec3::new(0.7, 0.0805, 0.5),
            radius: 0.04,
        },
    ];
    let w = arc_world(
        &[([0.7, 0.0, 0.5], 0.04), ([0.7, 0.0805, 0.5], 0.04)],
        [0.7, 0.04, 0.5],
        0.5,
        4,
    );
    let ropts = RenderOptions {
        occlusion: true,
        min_visible: 0.1,
    };
    let mut views = Vec::new();
    let mut cut_and_met = 0;
    for (i, pose) in w.views.iter().enumerate() {
        let (m, _) = pose.world_to_optical();
        let right = m.transpose() * Vec3::x();
        let toward = (pose.position - fruits[0].centre).normalize();
        let leaves: Vec<Leaf> = if i % 2 == 1 {
            vec![Leaf {
                centre: fruits[0].centre + toward * 0.1 + right * 0.045,
                normal: toward,
                radius: 0.04,
            }]
        } else {
            vec![]
        };
        let d = render(&w.intrinsics, pose, &fruits, &leaves, &ropts);
        let view = observation::View {
            pose: *pose,
            boxes: d.iter().map(|x| x.bbox).collect(),
            truncated: d.iter().map(|x| x.truncated).collect(),
        };
        let refv = trellis_perception::localise::objects::ViewRef {
            intrinsics: &w.intrinsics,
            pose,
            boxes: &view.boxes,
            truncated: &view.truncated,
        };
        let fv = trellis_perception::localise::fit::FitView::new(&refv);
        for (b, x) in d.iter().enumerate() {
            if x.fruit == 0 && x.truncated && fv.soft[b].iter().any(|&s| s) {
                cut_and_met += 1;
            }
        }
        views.push(view);
    }
    // the scene shows what it claims: a truncated box of the first fruit with a soft edge
    assert!(cut_and_met >= 1, "{cut_and_met}");
    let obs = Observation {
        intrinsics: w.intrinsics,
        views,
        grid: None,
        objects: None,
    };
    let out = observation::localize_on(
        &obs,
        Some(w.grid.clone()),
        &LocalizeOptions {
            min_views: 2,
            size_noise: 0.01,
            centre: trellis_perception::localise::objects::Centre::Fit,
            ..Default::default()
        },
    )
    .unwrap();
    for f in &fruits {
        let d = out
            .objects
            .iter()
            .map(|o| (o.position - f.centre).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(d < 0.001, "fruit at {:?}: nearest estimate {d} m", f.centre);
    }
}
