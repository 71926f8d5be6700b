//! Pixel and patch samplers: determinism, cycle coverage, state round trips, targets.

use std::collections::HashSet;

use candle_core::{DType, Device};
use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_core::dataset::View;
use iron_core::dataset::store::{ImageStore, StoreOptions};
use iron_core::image::Image;
use iron_neural::pixel_sampler::{
    PatchSampler, PatchSamplerState, PixelSampler, PixelSamplerState, TargetEncoding, ray_tensors,
};

/// The views' images in a store keeping `budget` bytes in memory (0: all in the spill file).
fn store(views: &[View], budget: u64) -> ImageStore {
    let options = StoreOptions {
        memory_budget: budget,
        spill_dir: None,
    };
    ImageStore::from_images(views.iter().map(|v| &v.image), &options).unwrap()
}

fn sizes() -> Vec<(u32, u32)> {
    vec![
        (16, 8),
        (5, 7),
        (32, 32),
        (9, 11),
        (12, 12),
        (40, 3),
        (8, 8),
    ]
}

/// A view whose pixel (i, j) has linear colour (i/100, j/100, image/100).
fn view(k: usize, w: u32, h: u32) -> View {
    let image = Image::from_fn(w as usize, h as usize, 3, |i, j, c| match c {
        0 => i as f32 / 100.0,
        1 => j as f32 / 100.0,
        _ => k as f32 / 100.0,
    });
    View {
        name: format!("{k}.png"),
        camera: Camera::look_at(DVec3::new(0.0, 0.0, 3.0), DVec3::ZERO, DVec3::Y, 40.0, w, h),
        image,
        mask: None,
    }
}

#[test]
fn pixel_sampler_is_deterministic_and_seed_dependent() {
    let draw = |seed| {
        let mut s = PixelSampler::new(sizes(), 64, seed).unwrap();
        (0..30).map(|_| s.next_pixels()).collect::<Vec<_>>()
    };
    let a = draw(7);
    assert_eq!(a, draw(7));
    assert_ne!(a, draw(8));
    for (img, px) in &a {
        let (w, h) = sizes()[*img];
        assert_eq!(px.len(), 64);
        assert!(px.iter().all(|&[i, j]| i < w && j < h));
    }
}

#[test]
fn every_image_once_per_cycle_and_reshuffled() {
    let n = sizes().len();
    let mut s = PixelSampler::new(sizes(), 4, 3).unwrap();
    let mut orders = Vec::new();
    for cycle in 0..6 {
        let order: Vec<usize> = (0..n).map(|_| s.next_pixels().0).collect();
        let set: HashSet<usize> = order.iter().copied().collect();
        assert_eq!(set.len(), n, "cycle {cycle}: {order:?}");
        assert_eq!(order, s.cycle_order(cycle));
        orders.push(order);
    }
    let distinct: HashSet<&Vec<usize>> = orders.iter().collect();
    assert!(
        distinct.len() >= 5,
        "orders should be reshuffled every cycle: {orders:?}"
    );
    assert_ne!(orders[0], (0..n).collect::<Vec<_>>());
}

#[test]
fn pixels_cover_the_image_uniformly() {
    // One 4x2 image: 80k pixels, each of the 8 positions near 1/8.
    let mut s = PixelSampler::new(vec![(4, 2)], 80_000, 1).unwrap();
    let (_, px) = s.next_pixels();
    let mut counts = [0usize; 8];
    for [i, j] in px {
        counts[(j * 4 + i) as usize] += 1;
    }
    for c in counts {
        assert!((c as f64 / 10_000.0 - 1.0).abs() < 0.05, "{counts:?}");
    }
}

#[test]
fn pixel_state_round_trip_continues_bit_for_bit() {
    let mut full = PixelSampler::new(sizes(), 32, 11).unwrap();
    let reference: Vec<_> = (0..40).map(|_| full.next_pixels()).collect();

    let mut first = PixelSampler::new(sizes(), 32, 11).unwrap();
    for _ in 0..17 {
        first.next_pixels();
    }
    let state = first.state();
    assert_eq!((state.draws, state.cycle, state.position), (17, 2, 3));
    let json = serde_json::to_string(&state).unwrap();
    let state: PixelSamplerState = serde_json::from_str(&json).unwrap();
    let mut resumed = PixelSampler::new(sizes(), 32, 0).unwrap(); // seed comes from the state
    resumed.restore(&state).unwrap();
    let rest: Vec<_> = (0..23).map(|_| resumed.next_pixels()).collect();
    assert_eq!(rest, reference[17..]);

    // Incompatible runs are refused.
    let mut other = PixelSampler::new(sizes(), 16, 11).unwrap();
    assert!(format!("{}", other.restore(&state).unwrap_err()).contains("batch 32"));
    let mut other = PixelSampler::new(sizes()[..3].to_vec(), 32, 11).unwrap();
    assert!(other.restore(&state).is_err());
    let bad = PixelSamplerState { cycle: 9, ..state };
    assert!(resumed.restore(&bad).is_err());
}

#[test]
fn batches_gather_gamma_and_linear_targets() {
    let views: Vec<View> = sizes()
        .iter()
        .enumerate()
        .map(|(k, &(w, h))| view(k, w, h))
        .collect();
    // In memory, half in the spill file, all in it: the same draws and targets.
    for budget in [u64::MAX, 3000, 0] {
        let store = store(&views, budget);
        assert_eq!(
            store.stats().resident_images == views.len(),
            budget == u64::MAX
        );
        let mut s = PixelSampler::for_store(&store, 10, 5).unwrap();
        let mut lin = s.clone();
        for _ in 0..9 {
            let b = s.next_batch(&store, TargetEncoding::Gamma).unwrap();
            let l = lin.next_batch(&store, TargetEncoding::Linear).unwrap();
            assert_eq!((b.image, &b.pixels), (l.image, &l.pixels));
            for (p, &[i, j]) in b.pixels.iter().enumerate() {
                let want = [i as f32 / 100.0, j as f32 / 100.0, b.image as f32 / 100.0];
                for c in 0..3 {
                    assert_eq!(l.target[3 * p + c], want[c]);
                    assert_eq!(b.target[3 * p + c], want[c].powf(1.0 / 2.2));
                }
            }
            let t = b.target_tensor(&Device::Cpu, DType::F32).unwrap();
            assert_eq!(t.dims(), &[10, 3]);
            let rays = b.rays(&views[b.image].camera);
            let (o, d) = ray_tensors(&rays, &Device::Cpu, DType::F32).unwrap();
            assert_eq!((o.dims(), d.dims()), (&[10usize, 3][..], &[10usize, 3][..]));
            let r0 = views[b.image]
                .camera
                .pixel_ray(b.pixels[0][0], b.pixels[0][1]);
            assert_eq!(rays[0], r0);
        }
        let fewer = self::store(&views[..2], budget);
        assert!(s.next_batch(&fewer, TargetEncoding::Gamma).is_err());
    }
    // Gamma targets clip like an 8-bit PNG would.
    let bright = View {
        image: Image::filled(1, 1, &[2.0, -1.0, 0.25]),
        ..view(0, 1, 1)
    };
    let one = store(&[bright], 0);
    let mut s = PixelSampler::new(vec![(1, 1)], 1, 0).unwrap();
    let g = s.next_batch(&one, TargetEncoding::Gamma).unwrap().target;
    assert_eq!(g, [1.0, 0.0, 0.25f32.powf(1.0 / 2.2)]);
    assert!(one.gather(0, &[[1, 0]]).is_err());
}

#[test]
fn patch_sampler_determinism_bounds_state_and_crop() {
    let sizes = vec![(16u32, 16u32), (20, 17), (64, 16)];
    let mut a = PatchSampler::new(sizes.clone(), 16, 9).unwrap();
    let mut b = PatchSampler::new(sizes.clone(), 16, 9).unwrap();
    let da: Vec<_> = (0..300).map(|_| a.next_patch()).collect();
    let db: Vec<_> = (0..300).map(|_| b.next_patch()).collect();
    assert_eq!(da, db);
    let mut seen_images = HashSet::new();
    let mut seen_x = HashSet::new();
    for p in &da {
        let (w, h) = sizes[p.image];
        assert!(p.x0 + 16 <= w && p.y0 + 16 <= h, "{p:?}");
        seen_images.insert(p.image);
        if p.image == 2 {
            seen_x.insert(p.x0);
        }
    }
    assert_eq!(seen_images.len(), 3);
    assert!(
        seen_x.len() > 30,
        "positions 0..=48 should be explored: {}",
        seen_x.len()
    );
    assert!(da.iter().any(|p| p.image == 0 && p.x0 == 0 && p.y0 == 0));

    // State round trip.
    let mut c = PatchSampler::new(sizes.clone(), 16, 9).unwrap();
    for _ in 0..100 {
        c.next_patch();
    }
    let st: PatchSamplerState =
        serde_json::from_str(&serde_json::to_string(&c.state()).unwrap()).unwrap();
    let mut d = PatchSampler::new(sizes.clone(), 16, 1).unwrap();
    d.restore(&st).unwrap();
    let rest: Vec<_> = (0..200).map(|_| d.next_patch()).collect();
    assert_eq!(rest, da[100..]);
    let mut e = PatchSampler::new(sizes.clone(), 8, 9).unwrap();
    assert!(e.restore(&st).is_err());

    // Crops.
    let views: Vec<View> = sizes
        .iter()
        .enumerate()
        .map(|(k, &(w, h))| view(k, w, h))
        .collect();
    for budget in [u64::MAX, 0] {
        let store = store(&views, budget);
        let mut d = d.clone();
        let (p, crop) = d.next_batch(&store, TargetEncoding::Linear).unwrap();
        assert_eq!((crop.width, crop.height), (16, 16));
        for (x, y) in [(0, 0), (3, 5), (15, 15)] {
            assert_eq!(
                crop.pixel(x, y),
                views[p.image]
                    .image
                    .pixel(p.x0 as usize + x, p.y0 as usize + y)
            );
        }
    }
    let (p, _) = d
        .next_batch(&store(&views, 0), TargetEncoding::Linear)
        .unwrap();
    assert_eq!(p.pixels()[16 * 5 + 3], [p.x0 + 3, p.y0 + 5]);

    // Images smaller than the patch are refused, naming the image.
    let err = PatchSampler::new(vec![(16, 16), (8, 30)], 16, 0).unwrap_err();
    assert!(format!("{err}").contains("image 1 (8x30)"), "{err}");
}

#[test]
fn invalid_samplers() {
    assert!(PixelSampler::new(vec![], 8, 0).is_err());
    assert!(PixelSampler::new(vec![(4, 4)], 0, 0).is_err());
    assert!(PixelSampler::new(vec![(4, 0)], 8, 0).is_err());
    assert!(PatchSampler::new(vec![(4, 4)], 0, 0).is_err());
}
