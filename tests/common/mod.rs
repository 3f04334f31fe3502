//! What several test binaries share.

/// The text of a recording property.
pub fn property(rrd: &std::path::Path, name: &str) -> String {
    let file = std::io::BufReader::new(std::fs::File::open(rrd).unwrap());
    let mut out = String::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        if let re_log_types::LogMsg::ArrowMsg(store, arrow) = msg.expect("decodable message") {
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("chunk");
            if store.is_recording() && chunk.entity_path().to_string() == format!("/__properties/{name}") {
                for texts in chunk.iter_component::<rerun::components::Text>("TextDocument:text".into()) {
                    out.extend(texts.iter().map(|t| t.as_str().to_string()));
                }
            }
        }
    }
    out
}
