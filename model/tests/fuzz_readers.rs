//! Property tests of everything that reads a user's file: arbitrary bytes and mutated valid
//! files never panic the scene reader, the trajectory reader or the checkpoint readers, and
//! whatever a reader accepts satisfies its documented invariants.

use proptest::prelude::*;
use uniworld_model::world::{self, io};

/// A JSON value of any shape, numbers included at the edges of f64's range.
fn any_json() -> impl Strategy<Value = serde_json::Value> {
    let leaf = prop_oneof![
        Just(serde_json::Value::Null),
        any::<bool>().prop_map(serde_json::Value::Bool),
        prop_oneof![any::<f64>().prop_filter("JSON has no NaN/Inf", |v| v.is_finite()), Just(1e308), Just(-1e308), Just(0.0), Just(-1.0)]
            .prop_map(|v| serde_json::json!(v)),
        any::<i64>().prop_map(|v| serde_json::json!(v)),
        "[a-z]{0,6}".prop_map(serde_json::Value::String),
    ];
    leaf.prop_recursive(3, 16, 4, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(serde_json::Value::Array),
            prop::collection::btree_map("[a-z]{1,4}", inner, 0..3).prop_map(|m| serde_json::Value::Object(m.into_iter().collect()))
        ]
    })
}

/// Every path to a leaf or container of `v`.
fn paths(v: &serde_json::Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    out.push(at.clone());
    match v {
        serde_json::Value::Object(m) => m.iter().for_each(|(k, c)| {
            at.push(k.clone());
            paths(c, at, out);
            at.pop();
        }),
        serde_json::Value::Array(a) => a.iter().enumerate().take(3).for_each(|(i, c)| {
            at.push(i.to_string());
            paths(c, at, out);
            at.pop();
        }),
        _ => {}
    }
}

fn set(v: &mut serde_json::Value, path: &[String], new: serde_json::Value) {
    let mut cur = v;
    for p in path {
        cur = match cur {
            serde_json::Value::Object(m) => m.get_mut(p).unwrap(),
            serde_json::Value::Array(a) => &mut a[p.parse::<usize>().unwrap()],
            _ => return,
        };
    }
    *cur = new;
}

/// A synthetic scene's metadata (not rendered) and every path into it, built once.
fn valid_scene_json() -> (serde_json::Value, Vec<Vec<String>>) {
    static SCENE: std::sync::OnceLock<(serde_json::Value, Vec<Vec<String>>)> = std::sync::OnceLock::new();
    SCENE
        .get_or_init(|| {
            let v = serde_json::to_value(world::scene::SyntheticScene::new(7).meta).unwrap();
            let mut out = Vec::new();
            paths(&v, &mut Vec::new(), &mut out);
            (v, out)
        })
        .clone()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn a_mutated_scene_is_read_or_refused_with_its_field(pick in any::<prop::sample::Index>(), value in any_json()) {
        let (mut v, all) = valid_scene_json();
        let path = pick.get(&all).clone();
        set(&mut v, &path, value);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("scene.json"), v.to_string()).unwrap();
        match io::read_meta(dir.path()) {
            Ok(m) => {
                prop_assert_eq!(m.current_frame, 19);
                prop_assert!(m.map.route_centerline.len() >= 2);
                prop_assert!(m.ego_states.iter().all(|e| e.x.abs() <= io::MAX_ABS_VALUE && e.vx.is_finite()));
                prop_assert!(m.agents.iter().all(|a| a.length > 0.0 && a.width > 0.0));
            }
            Err(e) => prop_assert!(e.to_string().contains("scene.json"), "{}", e),
        }
    }

    #[test]
    fn any_trajectory_text_is_read_or_refused(text in ".{0,200}", value in any_json()) {
        let dir = tempfile::tempdir().unwrap();
        for body in [text, value.to_string()] {
            let p = dir.path().join("t.json");
            std::fs::write(&p, &body).unwrap();
            if let Ok(w) = uniworld_model::eval::read_trajectory(&p) {
                prop_assert_eq!(w.len(), 8);
                prop_assert!(w.iter().flatten().all(|x| x.is_finite() && x.abs() <= 1e4));
            }
        }
    }

    #[test]
    fn arbitrary_checkpoint_bytes_never_panic(head in any::<u64>(), body in prop::collection::vec(any::<u8>(), 0..512), zip_like in any::<bool>()) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.safetensors");
        let mut bytes = if zip_like { b"PK\x03\x04".to_vec() } else { (head % 600).to_le_bytes().to_vec() };
        bytes.extend(&body);
        std::fs::write(&p, &bytes).unwrap();
        let _ = uniworld_model::weights::read_index(&p);
        let _ = uniworld_model::weights::read_tensors(&p);
        let _ = uniworld_model::vla::checkpoint::inspect(&p);
    }

    #[test]
    fn a_zip_with_an_arbitrary_pickle_never_panics(pickle in prop::collection::vec(any::<u8>(), 0..256)) {
        use std::io::Write;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        let mut z = zip::ZipWriter::new(std::fs::File::create(&p).unwrap());
        let stored = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
        z.start_file("archive/data.pkl", stored).unwrap();
        z.write_all(&[&b"\x80\x02"[..], &pickle, b"."].concat()).unwrap();
        z.finish().unwrap();
        let _ = uniworld_model::weights::read_index(&p);
        let _ = uniworld_model::weights::read_tensors(&p);
    }
}
