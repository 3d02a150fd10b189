//! The encoder's image set files: a set round-trips (colour exact, depth to the
//! millimetre, no return kept as none), files of the earlier format with f32 depth are
//! still read, and truncated or mislabelled files are refused naming the file and the
//! fault.

use std::path::PathBuf;

use learning::image_set::{IMAGE_SET_FORMAT, IMAGE_SET_FORMAT_V1, ImageSet, ImageSetMeta};
use safetensors::tensor::{Dtype, TensorView};

fn temp_path(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vocam-image-set-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!("{tag}.safetensors"))
}

/// Three 4x2 frames with distinct values, depths with and without returns.
fn small_set() -> ImageSet {
    let (n, w, h) = (3, 4, 2);
    ImageSet {
        meta: ImageSetMeta {
            format: IMAGE_SET_FORMAT.into(),
            count: n,
            width: w,
            height: h,
            seed: 5,
            generation: serde_json::json!({ "note": "test" }),
        },
        rgb: (0..3 * n * w * h).map(|i| (i * 7 % 256) as u8).collect(),
        depth_m: (0..n * w * h)
            .map(|i| {
                if i % 5 == 0 {
                    0.0
                } else {
                    0.3 + i as f32 * 0.0371
                }
            })
            .collect(),
        cube_position: (0..n).map(|i| [0.5, -0.1 * i as f32, 0.4]).collect(),
        visible_fraction: vec![1.0, 0.25, 0.0],
        qpos: (0..n)
            .map(|i| std::array::from_fn(|j| (i * 7 + j) as f32 * 0.1))
            .collect(),
    }
}

#[test]
fn an_image_set_round_trips_with_depth_to_the_millimetre() {
    let set = small_set();
    let path = temp_path("round-trip");
    set.save(&path).unwrap();
    let back = ImageSet::load(&path).unwrap();
    assert_eq!(back.meta, set.meta);
    assert_eq!(back.rgb, set.rgb);
    assert_eq!(back.cube_position, set.cube_position);
    assert_eq!(back.visible_fraction, set.visible_fraction);
    assert_eq!(back.qpos, set.qpos);
    for (i, (a, b)) in set.depth_m.iter().zip(&back.depth_m).enumerate() {
        assert!(
            (a - b).abs() <= 0.0005 + 1e-6,
            "pixel {i}: {a} m written, {b} m read"
        );
        assert_eq!(*a == 0.0, *b == 0.0, "pixel {i}: a missing return changed");
    }
    // Five bytes a pixel (not seven), beside the labels and the header.
    let file = std::fs::read(&path).unwrap();
    let header = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let labels = 4 * (3 + 1 + 7) * set.meta.count;
    assert_eq!(file.len(), 8 + header + labels + 5 * set.depth_m.len());
}

#[test]
fn a_file_of_the_earlier_format_with_f32_depth_is_still_read() {
    let set = small_set();
    let (n, h, w) = (set.meta.count, set.meta.height, set.meta.width);
    let f32s =
        |v: &mut dyn Iterator<Item = f32>| -> Vec<u8> { v.flat_map(f32::to_le_bytes).collect() };
    let depth = f32s(&mut set.depth_m.iter().copied());
    let cube = f32s(&mut set.cube_position.iter().flatten().copied());
    let visible = f32s(&mut set.visible_fraction.iter().copied());
    let qpos = f32s(&mut set.qpos.iter().flatten().copied());
    let meta = ImageSetMeta {
        format: IMAGE_SET_FORMAT_V1.into(),
        ..set.meta.clone()
    };
    let views = [
        (
            "rgb",
            TensorView::new(Dtype::U8, vec![n, h, w, 3], &set.rgb).unwrap(),
        ),
        (
            "depth_m",
            TensorView::new(Dtype::F32, vec![n, h, w], &depth).unwrap(),
        ),
        (
            "cube_position",
            TensorView::new(Dtype::F32, vec![n, 3], &cube).unwrap(),
        ),
        (
            "visible_fraction",
            TensorView::new(Dtype::F32, vec![n], &visible).unwrap(),
        ),
        (
            "qpos",
            TensorView::new(Dtype::F32, vec![n, 7], &qpos).unwrap(),
        ),
    ];
    let header = std::collections::HashMap::from([(
        "vocam".to_string(),
        serde_json::to_string(&meta).unwrap(),
    )]);
    let path = temp_path("v1");
    std::fs::write(&path, safetensors::serialize(views, Some(header)).unwrap()).unwrap();
    let back = ImageSet::load(&path).unwrap();
    assert_eq!(back.depth_m, set.depth_m, "f32 depth read exactly");
    assert_eq!(back.rgb, set.rgb);
    assert_eq!(
        back.meta.format, IMAGE_SET_FORMAT,
        "read into the current format"
    );
}

#[test]
fn truncated_or_mislabelled_image_set_files_are_refused_naming_the_file() {
    let set = small_set();
    let path = temp_path("whole");
    set.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let truncated = temp_path("truncated");
    std::fs::write(&truncated, &bytes[..bytes.len() - 10]).unwrap();
    let err = ImageSet::load(&truncated).unwrap_err().to_string();
    // The last tensor in the file, the colour, is the one cut short.
    assert!(
        err.contains("truncated.safetensors") && err.contains("'rgb'"),
        "{err}"
    );
    let tiny = temp_path("tiny");
    std::fs::write(&tiny, &bytes[..5]).unwrap();
    let err = ImageSet::load(&tiny).unwrap_err().to_string();
    assert!(
        err.contains("tiny.safetensors") && err.contains("header"),
        "{err}"
    );
    // A count the tensors do not hold.
    let mut wrong = set.clone();
    wrong.meta.count = 4;
    let err = wrong.save(&temp_path("wrong")).unwrap_err().to_string();
    assert!(err.contains("4 images"), "{err}");
    assert!(!temp_path("wrong").exists(), "nothing written");
    let missing = temp_path("missing-file");
    let err = ImageSet::load(&missing).unwrap_err().to_string();
    assert!(err.contains("missing-file.safetensors"), "{err}");
}
