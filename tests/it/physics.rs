//! Physics: HU to attenuation, raw attenuation, Beer-Lambert, masks, and HU extremes.

use crate::common::*;

use std::sync::Arc;

use drr::scene::{HuConversion, MU_WATER_PER_MM, RenderOptions, apply_mask, apply_options};

/// A 20 mm cube of `value` (1 mm voxels) and a ray straight through it along x.
fn cube(value: f32) -> (Arc<drr::Volume>, drr::Projection) {
    let vol = volume([20, 20, 20], [1.0; 3], [-9.5; 3], move |_, _, _| value);
    (
        vol,
        parallel(
            [1.0, 0.0, 0.0],
            [40.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, -1.0],
            1,
            1,
            1.0,
        ),
    )
}

fn render_with(
    graph: &str,
    opts: &RenderOptions,
    vol: &Arc<drr::Volume>,
    p: &drr::Projection,
) -> drr::Image {
    let mut g = drr::parse_graph("g", graph).unwrap();
    apply_options(&mut g, opts).unwrap();
    let mut r = drr::Renderer::new(&sim(1), Arc::new(g), vol.clone(), [p.rows, p.cols]).unwrap();
    r.render(p).unwrap()
}

fn exact() -> RenderOptions {
    RenderOptions {
        model: Some(drr::brick::Model::Exact),
        ..RenderOptions::default()
    }
}

#[test]
fn linear_hu_conversion_over_the_whole_hu_range() {
    // mu = mu_water (1 + HU / 1000), clamped at 0: air and below give nothing, and nothing is
    // clamped at the top (metal implants keep their contrast).
    for hu in [-3024.0f32, -1000.0, -500.0, 0.0, 1000.0, 3000.0, 30000.0] {
        let (vol, p) = cube(hu);
        let v = render_with(drr::DEFAULT_GRAPH, &exact(), &vol, &p).at(0, 0) as f64;
        let mu = (MU_WATER_PER_MM as f64 * (1.0 + hu as f64 / 1000.0)).max(0.0);
        let expected = mu * 20.0;
        assert!(
            (v - expected).abs() <= 1e-5 * expected.max(1e-3),
            "HU {hu}: {v}, expected {expected}"
        );
    }
    // --mu-water changes the scale.
    let (vol, p) = cube(0.0);
    let opts = RenderOptions {
        hu_conversion: Some(HuConversion::Linear {
            mu_water_per_mm: 0.022,
        }),
        ..exact()
    };
    let v = render_with(drr::DEFAULT_GRAPH, &opts, &vol, &p).at(0, 0);
    assert!((v - 0.44).abs() < 1e-5, "{v}");
}

#[test]
fn no_conversion_integrates_the_voxel_values() {
    let (vol, p) = cube(0.05);
    let opts = RenderOptions {
        hu_conversion: Some(HuConversion::None),
        ..exact()
    };
    let v = render_with(drr::DEFAULT_GRAPH, &opts, &vol, &p).at(0, 0);
    assert!((v - 1.0).abs() < 1e-5, "{v}");
}

#[test]
fn a_graph_without_a_conversion_gets_one_when_asked() {
    let (vol, p) = cube(1000.0);
    let opts = RenderOptions {
        hu_conversion: Some(HuConversion::Linear {
            mu_water_per_mm: 0.02,
        }),
        ..exact()
    };
    let minimal =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/graphs/minimal.ron"))
            .unwrap();
    let v = render_with(&minimal, &opts, &vol, &p).at(0, 0);
    assert!((v - 0.8).abs() < 1e-5, "{v}");
}

#[test]
fn exponential_gives_the_transmitted_fraction_and_underflows_to_zero() {
    let (vol, p) = cube(0.05);
    let opts = RenderOptions {
        hu_conversion: Some(HuConversion::None),
        exponential: true,
        ..exact()
    };
    let v = render_with(drr::DEFAULT_GRAPH, &opts, &vol, &p).at(0, 0);
    assert!((v - (-1.0f32).exp()).abs() < 1e-6, "{v}");
    // 20 mm of 10 /mm: an optical depth of 200, below the smallest float (exp(-104)).
    let (vol, p) = cube(10.0);
    let v = render_with(drr::DEFAULT_GRAPH, &opts, &vol, &p).at(0, 0);
    assert_eq!(v, 0.0, "dense paths transmit nothing, and never NaN");
}

#[test]
fn a_mask_keeps_only_the_chosen_labels() {
    // Two cubes side by side along y, labels 1 and 2; the ray through each sees only its own.
    let vol = volume([10, 20, 10], [1.0; 3], [-4.5, -9.5, -4.5], |_, y, _| {
        if y < 10 { 0.03 } else { 0.07 }
    });
    let mask = volume([10, 20, 10], [1.0; 3], [-4.5, -9.5, -4.5], |_, y, _| {
        if y < 10 { 1.0 } else { 2.0 }
    });
    let p = parallel(
        [1.0, 0.0, 0.0],
        [40.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        1,
        2,
        10.0,
    );
    let opts = RenderOptions {
        hu_conversion: Some(HuConversion::None),
        ..exact()
    };
    for (labels, want) in [
        (vec![1], [0.3, 0.0]),
        (vec![2], [0.0, 0.7]),
        (vec![1, 2], [0.3, 0.7]),
    ] {
        let masked = Arc::new(apply_mask(&vol, &mask, &labels, 0.0).unwrap());
        let img = render_with(drr::DEFAULT_GRAPH, &opts, &masked, &p);
        for (k, w) in want.iter().enumerate() {
            assert!(
                (img.at(0, k) - w).abs() < 1e-5,
                "labels {labels:?}: pixel {k} = {}",
                img.at(0, k)
            );
        }
    }
    // A mask on another grid is refused, naming the difference.
    let other = volume([10, 20, 11], [1.0; 3], [-4.5, -9.5, -4.5], |_, _, _| 1.0);
    let e = apply_mask(&vol, &other, &[1], 0.0).unwrap_err().to_string();
    assert!(e.contains("dims"), "{e}");
}

#[test]
fn the_stated_water_attenuation_is_the_default() {
    assert_eq!(MU_WATER_PER_MM, 0.0194);
    // The shipped graphs use it.
    for f in ["default.ron", "transmission.ron", "bricks.ron"] {
        let text =
            std::fs::read_to_string(format!("{}/graphs/{f}", env!("CARGO_MANIFEST_DIR"))).unwrap();
        assert!(text.contains("HuToMu(mu_water_per_mm: 0.0194)"), "{f}");
    }
}
