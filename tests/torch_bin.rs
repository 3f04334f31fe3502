//! The release's PyTorch `.bin` format, end to end on tiny data: `scripts/torch_bin.py` writes
//! the backbone parity fixture's weights as a real PyTorch zip; the binary loads it through the
//! same code as the released file and must reproduce the fixture's numbers.

use std::path::{Path, PathBuf};
use std::process::Command;
use uniworld_model::weights::{read_index, read_tensors, read_tensors_as};

mod support;

fn uniworld() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uniworld"))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/parity")
}

/// Runs `scripts/torch_bin.py` with the project's Python (scripts/setup.sh).
fn torch_bin(args: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/torch_bin.py");
    let o = Command::new(support::python()).arg(script).args(args).output().expect("python3 runs");
    assert!(o.status.success(), "torch_bin.py {args:?}: {} (its requirements: scripts/setup.sh)", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_pytorch_bin_written_from_the_parity_weights_reproduces_the_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let st = fixtures().join("backbone_weights.safetensors");
    let bin = d.join("backbone_weights.bin");
    torch_bin(&["from-safetensors", st.to_str().unwrap(), bin.to_str().unwrap()]);
    // The index alone (no data) names the same tensors with the same shapes.
    let (a, b) = (read_index(&st).unwrap(), read_index(&bin).unwrap());
    assert_eq!(a, b, "the .bin's index equals the safetensors'");
    // Every tensor bit for bit.
    let (ta, tb) = (read_tensors(&st).unwrap(), read_tensors(&bin).unwrap());
    for (k, t) in &ta {
        let diff = (t - &tb[k]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0, "{k}");
    }
    // The parity check itself, with the fixture pointed at the .bin.
    let mut j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixtures().join("backbone.json")).unwrap()).unwrap();
    j["weights_file"] = serde_json::json!("backbone_weights.bin");
    std::fs::write(d.join("backbone.json"), j.to_string()).unwrap();
    std::fs::copy(fixtures().join("backbone_io.safetensors"), d.join("backbone_io.safetensors")).unwrap();
    let o = uniworld().args(["parity"]).arg(d).args(["--only", "backbone"]).output().unwrap();
    assert!(o.status.success(), "parity on the .bin: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let o = uniworld().args(["checkpoint", "inspect"]).arg(&bin).output().unwrap();
    let listing = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && listing.contains(&format!("{} tensors", a.len())), "{listing}");
}

#[test]
fn a_bf16_bin_reads_as_its_rounded_values_and_casts_as_it_loads() {
    let dir = tempfile::tempdir().unwrap();
    let st = fixtures().join("backbone_weights.safetensors");
    let bin = dir.path().join("bf16.bin");
    torch_bin(&["from-safetensors", st.to_str().unwrap(), bin.to_str().unwrap(), "--dtype", "bf16"]);
    assert!(read_index(&bin).unwrap().values().all(|m| m.dtype == candle_core::DType::BF16));
    let want = read_tensors(&st).unwrap();
    let got = read_tensors_as(&bin, Some(candle_core::DType::F32)).unwrap();
    for (k, t) in &want {
        assert_eq!(got[k].dtype(), candle_core::DType::F32, "{k} cast as read");
        let rounded = t.to_dtype(candle_core::DType::BF16).unwrap().to_dtype(candle_core::DType::F32).unwrap();
        let diff = (rounded - &got[k]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0, "{k}: bf16 round to nearest even, as torch stores it");
    }
}

#[test]
fn malformed_bins_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let st = fixtures().join("backbone_weights.safetensors");
    // A state dict wrapped under a key.
    let wrapped = d.join("wrapped.bin");
    torch_bin(&["from-safetensors", st.to_str().unwrap(), wrapped.to_str().unwrap(), "--prefix", "module"]);
    let err = read_tensors(&wrapped).unwrap_err().to_string();
    assert!(err.contains("wrapped.bin") && err.contains("wrapped under a key"), "{err}");
    // A zip with no pickle.
    let script = "import zipfile,sys\nwith zipfile.ZipFile(sys.argv[1],'w') as z: z.writestr('archive/other.txt','x')\n";
    let nopkl = d.join("nopkl.bin");
    assert!(Command::new(support::python()).args(["-c", script]).arg(&nopkl).status().unwrap().success());
    let err = read_tensors(&nopkl).unwrap_err().to_string();
    assert!(err.contains("data.pkl"), "{err}");
    // A pickle of a million nested lists (used to overflow the stack and abort).
    let deep = d.join("deep.bin");
    let script = "import zipfile,sys\nn=1000000\np=b'\\x80\\x02'+b']'*n+b'a'*(n-1)+b'.'\nwith zipfile.ZipFile(sys.argv[1],'w') as z: z.writestr('archive/data.pkl',p)\n";
    assert!(Command::new(support::python()).args(["-c", script]).arg(&deep).status().unwrap().success());
    let o = uniworld().args(["checkpoint", "inspect"]).arg(&deep).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && err.contains("deep.bin"), "exit {:?}: {err}", o.status);
}
