//! Behaviour pinned across refactors: the demo recording of one seed (every logged value of
//! every entity, timings aside) and the eval table of ten held-out seeds, compared with goldens
//! written by the code before the library/CLI split (`tests/golden/`).
//!
//! The goldens are float-exact, so they hold on the CPU family they were written on (the header
//! names it); elsewhere the test compares what does not depend on rounding (entities,
//! components, row counts, table rows) and says so. `UNIWORLD_BLESS=1` rewrites them.

use re_chunk::external::arrow::array::Array;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn uniworld() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uniworld"))
}

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(name)
}

/// The instruction sets that decide float rounding in candle's gemm and our kernels.
fn cpu_family() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let f = [
            ("avx512f", is_x86_feature_detected!("avx512f")),
            ("avx2", is_x86_feature_detected!("avx2")),
            ("fma", is_x86_feature_detected!("fma")),
        ];
        f.iter().map(|(n, on)| format!("{n}={}", if *on { "yes" } else { "no" })).collect::<Vec<_>>().join(",")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH.to_string()
    }
}

/// Numbers followed by " ms" (timings inside log lines) become "# ms".
fn without_timings(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(i) = rest.find(" ms") {
        let head = &rest[..i];
        let keep = head.trim_end_matches(|c: char| c.is_ascii_digit() || c == '.');
        out.push_str(keep);
        if keep.len() != head.len() {
            out.push('#');
        }
        out.push_str(" ms");
        rest = &rest[i + 3..];
    }
    out.push_str(rest);
    out
}

/// One line per logged row and component, sorted: entity, component, its times on `step` and
/// `sim_time`, and a hash of the value (paths of this checkout and timings normalised). The
/// batcher may cut rows into chunks differently from run to run; rows are what is compared.
fn digest(rrd: &Path) -> Vec<String> {
    use sha2::{Digest, Sha256};
    let repo = env!("CARGO_MANIFEST_DIR");
    let file = std::io::BufReader::new(std::fs::File::open(rrd).unwrap());
    let mut lines = Vec::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        let re_log_types::LogMsg::ArrowMsg(store, arrow) = msg.expect("decodable message") else { continue };
        if !store.is_recording() {
            continue;
        }
        let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("chunk");
        let entity = chunk.entity_path().to_string();
        if entity.starts_with("/timing") {
            continue;
        }
        let times: BTreeMap<String, &[i64]> = chunk
            .timelines()
            .iter()
            .filter(|(n, _)| ["step", "sim_time"].contains(&n.as_str()))
            .map(|(n, c)| (n.to_string(), c.times_raw()))
            .collect();
        for col in chunk.components().values() {
            let list = &col.list_array;
            for row in 0..chunk.num_rows() {
                if list.is_null(row) {
                    continue;
                }
                // A compact copy of the row: Debug of a slice of a union prints its parents'
                // whole child arrays, which hold whatever else the batcher put in the chunk.
                let row_value = list.value(row);
                let data = row_value.to_data();
                let mut copy = re_chunk::external::arrow::array::MutableArrayData::new(vec![&data], false, data.len());
                copy.extend(0, 0, data.len());
                let value = format!("{:?}", re_chunk::external::arrow::array::make_array(copy.freeze()));
                let value = without_timings(&value.replace(repo, "<repo>"));
                let hash = Sha256::digest(value.as_bytes());
                let at: Vec<String> = times.iter().map(|(n, t)| format!("{n}={}", t[row])).collect();
                lines.push(format!("{entity} {} [{}] {:x}", col.descriptor.component, at.join(" "), hash));
            }
        }
    }
    lines.sort();
    lines
}

/// The part of a digest line that does not depend on float rounding.
fn shape(line: &str) -> String {
    line.rsplit_once(' ').map(|(head, _)| head.to_string()).unwrap_or_default()
}

/// Compares `lines` with the golden `name` (header: the CPU family), or rewrites it.
fn check(name: &str, lines: &[String], loose: impl Fn(&str) -> String) {
    let path = golden(name);
    let header = format!("# cpu: {}", cpu_family());
    if std::env::var_os("UNIWORLD_BLESS").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, format!("{header}\n{}\n", lines.join("\n"))).unwrap();
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e} (UNIWORLD_BLESS=1 writes it)", path.display()));
    let (want_header, want) = text.split_once('\n').unwrap();
    let want: Vec<&str> = want.lines().collect();
    let exact = want_header == header;
    let (a, b): (Vec<String>, Vec<String>) = if exact {
        (lines.to_vec(), want.iter().map(|s| s.to_string()).collect())
    } else {
        eprintln!("{name}: written on `{want_header}`, this CPU is `{header}`: comparing without values");
        (lines.iter().map(|l| loose(l)).collect(), want.iter().map(|l| loose(l)).collect())
    };
    let missing: Vec<&String> = b.iter().filter(|l| !a.contains(l)).take(10).collect();
    let extra: Vec<&String> = a.iter().filter(|l| !b.contains(l)).take(10).collect();
    assert!(a == b, "{name} differs from the golden ({} vs {} lines)\nmissing: {missing:#?}\nnew: {extra:#?}", a.len(), b.len());
}

#[test]
fn the_demo_recording_of_a_seed_logs_the_golden_values() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo.rrd");
    let o = uniworld().args(["demo", "--seed", "0", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check("demo-seed0.digest", &digest(&out), shape);
}

#[test]
fn the_eval_table_of_ten_held_out_seeds_is_the_golden_one() {
    let o = uniworld().args(["eval", "--seeds", "1000..1010"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table: Vec<String> = String::from_utf8(o.stdout).unwrap().lines().map(str::to_string).collect();
    // Without the exact CPU: the same rows (method and scene count).
    check("eval-1000-1010.md", &table, |l| l.split(" | ").take(2).collect::<Vec<_>>().join(" | "));
}
