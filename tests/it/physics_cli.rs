//! The physics flags of `drr render`: none of them plans no physics node; each adds its nodes
//! to the plan; bad values exit 2 naming the flag.

use crate::common::binary::{assert_success, drr, f32s_le};

const SCENE: &[&str] = &[
    "render",
    "--phantom",
    "32 32 24",
    "--dim",
    "16 16",
    "--plan",
];

fn render(dir: &std::path::Path, extra: &[&str]) -> std::process::Output {
    let args: Vec<&str> = SCENE.iter().chain(extra).copied().collect();
    drr(dir, &args)
}

#[test]
fn no_physics_flag_plans_no_physics_node() {
    let dir = tempfile::tempdir().unwrap();
    let out = render(dir.path(), &["-o", "plain.raw"]);
    assert_success(&out);
    let plan = String::from_utf8_lossy(&out.stdout);
    for node in ["material", "spectrum", "detector"] {
        assert!(!plan.contains(node), "{node} in the plan:\n{plan}");
    }
}

#[test]
fn physics_flags_add_their_nodes_and_render() {
    let dir = tempfile::tempdir().unwrap();
    let flags = [
        "-o",
        "poly.raw",
        "--spectrum",
        "80kVp",
        "--bins",
        "16",
        "--scatter",
        "0.3",
        "--scatter-sigma",
        "3",
        "--photons",
        "1e4",
        "--seed",
        "5",
    ];
    let out = render(dir.path(), &flags);
    assert_success(&out);
    let plan = String::from_utf8_lossy(&out.stdout);
    for node in ["march[0]", "spectrum", "detector"] {
        assert!(plan.contains(node), "no {node} in the plan:\n{plan}");
    }
    // One march for the three materials.
    for node in ["material0", "march2"] {
        assert!(!plan.contains(node), "{node} in the plan:\n{plan}");
    }
    let v = f32s_le(&std::fs::read(dir.path().join("poly.raw")).unwrap());
    assert_eq!(v.len(), 256);
    assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
    assert!(
        v.iter().any(|&x| x > 0.5),
        "the phantom must attenuate: {v:?}"
    );
    // The same seed, the same image.
    let again = render(
        dir.path(),
        &[&flags[..1], &["again.raw"], &flags[2..]].concat(),
    );
    assert_success(&again);
    assert_eq!(
        std::fs::read(dir.path().join("again.raw")).unwrap(),
        f32s_le_bytes(&v)
    );
}

fn f32s_le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn bad_physics_values_exit_2_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    for (flags, needle) in [
        (&["--spectrum", "120kVp", "--bins", "0"][..], "--bins"),
        (
            &["--spectrum", "120kVp", "--materials", "air,water"][..],
            "--materials",
        ),
        (
            &["--spectrum", "120kVp", "--materials", "air,unobtainium:0"][..],
            "unobtainium",
        ),
        (
            &["--spectrum", "no_such_spectrum.csv"][..],
            "no_such_spectrum.csv",
        ),
        (&["--photons", "-3"][..], "--photons"),
        (&["--electronic-sigma", "2"][..], "--photons"),
        (
            &["--scatter", "0.5", "--scatter-sigma", "0"][..],
            "--scatter-sigma",
        ),
    ] {
        let out = render(dir.path(), flags);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flags:?}: {err}");
        assert!(err.contains(needle), "{flags:?}: {err}");
        assert!(!err.contains("panicked"), "{flags:?}: {err}");
    }
}
