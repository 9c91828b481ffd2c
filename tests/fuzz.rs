//! Mutation fuzzing of the parsers a user's files reach, bounded in time:
//! a checkpoint through `Agent::open`, a config TOML through `Config::from_toml` and
//! `validate`, a plugin manifest through `Manifest::read`, and a replay episode file through
//! `Replay::open`, `read_episode` and `sample`. Each input is a real file of the tiny preset,
//! mutated at random (bit flips, byte overwrites, truncation, chunk duplication; for configs —
//! a TOML file or the JSON config inside a checkpoint's metadata — a leaf replaced by an
//! extreme value, which reaches model construction when the rest still parses). Every call must return — `Ok` or a typed error —
//! and never panic. The seed and the mutated bytes of a panicking case are written next to
//! the test's temp folder and named in the failure.
//!
//!     REVERIE_FUZZ_SECONDS=600 cargo test --release -p reverie-tests --test fuzz -- --nocapture
//!
//! (default 8 s per target; CI runs the default).

use std::path::Path;

use reverie::plugin::Manifest;
use reverie::replay::{Episode, Replay, ReplaySpec};
use reverie::train::Config;
use reverie::{Agent, AgentOptions};
use reverie_tests::{build_dir, fuzz, train_tiny, Stream};

/// One to four byte-level mutations of `input`; `focus` bytes at the start (a header) take
/// half of them.
fn mutate(input: &[u8], focus: usize, r: &mut Stream) -> Vec<u8> {
    let mut b = input.to_vec();
    for _ in 0..1 + r.below(4) {
        if b.is_empty() {
            b.push(r.word() as u8);
            continue;
        }
        let at = if focus > 0 && r.below(2) == 0 {
            r.below(focus.min(b.len()))
        } else {
            r.below(b.len())
        };
        match r.below(5) {
            0 => b[at] ^= 1 << r.below(8),
            1 => b[at] = [0u8, 0xff, b'"', b'{', b'9', 0x80][r.below(6)],
            2 => b.truncate(at),
            3 => {
                let end = (at + 1 + r.below(64)).min(b.len());
                let chunk = b[at..end].to_vec();
                let to = r.below(b.len());
                b.splice(to..to, chunk);
            }
            _ => {
                let end = (at + 1 + r.below(16)).min(b.len());
                b.drain(at..end);
            }
        }
    }
    b
}

/// Runs `case(seed)` for the time budget; a panic fails the test naming the target and seed.
#[test]
fn checkpoints_configs_manifests_and_replay_files_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = train_tiny(&dir.path().join("run"), "tiny");
    checkpoint_target(dir.path(), &checkpoint);
    checkpoint_config_target(dir.path(), &checkpoint);
    config_target();
    manifest_target(dir.path());
    replay_target(dir.path());
}

fn checkpoint_target(dir: &Path, file: &Path) {
    let good = std::fs::read(file).unwrap();
    let header = 8 + u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let path = dir.join("mutated.safetensors");
    fuzz("checkpoint", |seed| {
        let bytes = mutate(&good, header, &mut Stream(seed));
        std::fs::write(&path, &bytes).unwrap();
        let opts = AgentOptions {
            planner: Some("actor".into()),
            plugin_path: vec![build_dir()],
            ..Default::default()
        };
        match Agent::open(&path, opts) {
            Ok(_) => true,
            Err(e) => {
                assert!(!e.to_string().is_empty(), "an empty error");
                false
            }
        }
    });
}

/// The checkpoint with one to three leaves of its metadata's `config` (JSON) replaced.
fn checkpoint_config_target(dir: &Path, file: &Path) {
    use safetensors::{tensor::TensorView, SafeTensors};
    let bytes = std::fs::read(file).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let metadata = header.metadata().clone().unwrap_or_default();
    let config: serde_json::Value = serde_json::from_str(&metadata["config"]).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let tensors: Vec<(String, TensorView<'_>)> = st.tensors();
    let path = dir.join("config-mutated.safetensors");
    fuzz("checkpoint config", |seed| {
        let r = &mut Stream(seed);
        let mut c = config.clone();
        for _ in 0..1 + r.below(3) {
            replace_json_leaf(&mut c, r);
        }
        let mut md = metadata.clone();
        md.insert("config".into(), c.to_string());
        let views = tensors.iter().map(|(n, v)| (n.as_str(), v.clone()));
        std::fs::write(&path, safetensors::serialize(views, Some(md)).unwrap()).unwrap();
        let opts = AgentOptions {
            planner: Some("actor".into()),
            plugin_path: vec![build_dir()],
            ..Default::default()
        };
        Agent::open(&path, opts).is_ok()
    });
}

/// As [`replace_leaf`], for JSON.
fn replace_json_leaf(v: &mut serde_json::Value, r: &mut Stream) {
    use serde_json::Value;
    match v {
        Value::Object(o) if !o.is_empty() => {
            let k = o.keys().nth(r.below(o.len())).unwrap().clone();
            replace_json_leaf(o.get_mut(&k).unwrap(), r);
        }
        Value::Array(a) if !a.is_empty() => {
            let i = r.below(a.len());
            replace_json_leaf(&mut a[i], r);
        }
        leaf => {
            *leaf = match extreme(r) {
                toml::Value::Integer(i) => i.into(),
                toml::Value::Float(f) => {
                    serde_json::Number::from_f64(f).map_or(Value::Null, Value::Number)
                }
                toml::Value::String(s) => s.into(),
                toml::Value::Boolean(b) => b.into(),
                _ => Value::Null,
            }
        }
    }
}

/// Extreme values a config leaf is replaced with.
fn extreme(r: &mut Stream) -> toml::Value {
    use toml::Value::*;
    match r.below(9) {
        0 => Integer(0),
        1 => Integer(-1),
        2 => Integer(i64::MAX),
        3 => Integer(1 << 40),
        4 => Float(f64::NAN),
        5 => Float(-1e30),
        6 => Float(1e-300),
        7 => String(["", "x", "\u{0}", "dmc:", "pixels"][r.below(5)].into()),
        _ => Boolean(r.below(2) == 0),
    }
}

/// Replaces one random leaf of `v` (depth first, by a random index) with an extreme value.
fn replace_leaf(v: &mut toml::Value, r: &mut Stream) {
    match v {
        toml::Value::Table(t) if !t.is_empty() => {
            let k = t.keys().nth(r.below(t.len())).unwrap().clone();
            replace_leaf(t.get_mut(&k).unwrap(), r);
        }
        toml::Value::Array(a) if !a.is_empty() => {
            let i = r.below(a.len());
            replace_leaf(&mut a[i], r);
        }
        leaf => *leaf = extreme(r),
    }
}

fn config_target() {
    let presets = [
        include_str!("../configs/tiny.toml"),
        include_str!("../configs/tiny-pixels.toml"),
        include_str!("../configs/cpu.toml"),
    ];
    // The full config a run stores (every key), so leaves cover every field, not only a preset's.
    let full: Vec<String> = presets
        .iter()
        .map(|p| toml::to_string(&Config::from_toml(p).unwrap()).unwrap())
        .collect();
    fuzz("config", |seed| {
        let r = &mut Stream(seed);
        let text = if r.below(2) == 0 {
            let mut v: toml::Value = toml::from_str(&full[r.below(full.len())]).unwrap();
            for _ in 0..1 + r.below(3) {
                replace_leaf(&mut v, r);
            }
            toml::to_string(&v).unwrap_or_default()
        } else {
            let p = full[r.below(full.len())].as_bytes();
            String::from_utf8_lossy(&mutate(p, 0, r)).into_owned()
        };
        match Config::from_toml(&text) {
            Ok(cfg) => {
                let valid = cfg.validate().is_ok();
                let _ = cfg.domain();
                let _ = cfg.env_plugin();
                valid
            }
            Err(_) => false,
        }
    });
}

fn manifest_target(dir: &Path) {
    let good = std::fs::read(build_dir().join("libreverie_env_pointmass.plugin.toml")).unwrap();
    let path = dir.join("libfuzzed.plugin.toml");
    fuzz("manifest", |seed| {
        std::fs::write(&path, mutate(&good, 0, &mut Stream(seed))).unwrap();
        Manifest::read(&path).is_ok()
    });
}

fn replay_target(dir: &Path) {
    let spec = ReplaySpec {
        pixels: (4, 4, 3),
        state_dim: 3,
        action_dim: 2,
        context_dim: 1,
    };
    let src = dir.join("replay-src");
    let mut replay = Replay::open(&src, spec, 10_000, 1).unwrap();
    let mut ep = Episode::default();
    for t in 0..20 {
        let f = t as f32;
        ep.push(&[t as u8; 48], &[f; 3], &[0.5; 2], f, 1.0, &[0.0]);
    }
    replay.add_episode(&ep).unwrap();
    replay.checkpointed().unwrap();
    let file = std::fs::read_dir(&src)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "bin"))
        .expect("the replay wrote an episode file");
    let name = file.file_name().unwrap().to_owned();
    let good = std::fs::read(&file).unwrap();
    let fuzzed = dir.join("replay-fuzz");
    fuzz("replay", |seed| {
        let r = &mut Stream(seed);
        std::fs::create_dir_all(&fuzzed).unwrap();
        std::fs::write(fuzzed.join(&name), mutate(&good, 32, r)).unwrap();
        let Ok(replay) = Replay::open(&fuzzed, spec, 10_000, 1) else {
            return false;
        };
        let mut rng = reverie_nn::Rng::new(seed);
        let read = (0..replay.num_episodes()).all(|i| replay.read_episode(i).is_ok());
        let sampled = !replay.can_sample(8) || replay.sample(&mut rng, 2, 8).is_ok();
        read && sampled
    });
}
