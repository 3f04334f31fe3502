//! Where a recording goes: the `.partial` file, plus a gRPC server and/or a viewer connection.

use anyhow::{bail, Context, Result};
use std::path::Path;

/// Live viewing in addition to the file.
#[derive(Debug, Clone, Default)]
pub struct Live {
    /// Serve gRPC on this address (`rerun --connect rerun+http://ADDR/proxy`).
    pub serve: Option<String>,
    /// Stream to a running viewer at this address or URL.
    pub connect: Option<String>,
}

/// Puts the calling thread (Linux: per thread; threads it spawns inherit it) under SCHED_IDLE,
/// so the recorder runs in the gaps the model leaves: at a mere nice level it still takes a
/// core now and then, and every fork-join kernel of the model then waits for its straggler.
/// Falls back to nice 19 where SCHED_IDLE is refused.
pub fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: sched_setscheduler / setpriority on the calling thread only change its scheduling.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        if libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) != 0 {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, 19);
        }
    }
}

/// How long `--connect` waits for the viewer to answer, and the final flush for every sink.
pub const CONNECT_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);
pub const FLUSH_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(120);

/// Checks the live sinks before any work: `--serve`'s address binds (port 0 resolved to the
/// port the system gives) and something listens at `--connect`'s. Returns them resolved.
pub fn check_live(live: &Live) -> Result<Live> {
    let mut out = live.clone();
    if let Some(addr) = &live.serve {
        let sock: std::net::SocketAddr = addr.parse().with_context(|| format!("--serve {addr}: expected IP:PORT"))?;
        let listener = std::net::TcpListener::bind(sock)
            .with_context(|| format!("--serve: cannot bind {sock} (in use, or not an address of this machine)"))?;
        let bound = listener.local_addr().with_context(|| format!("--serve: {sock}"))?;
        drop(listener);
        out.serve = Some(bound.to_string());
    }
    if let Some(target) = &live.connect {
        let url = if target.contains("://") { target.clone() } else { format!("rerun+http://{target}/proxy") };
        let hostport = url.split("://").nth(1).and_then(|r| r.split('/').next()).unwrap_or_default().to_string();
        use std::net::ToSocketAddrs;
        let addrs: Vec<std::net::SocketAddr> = hostport
            .to_socket_addrs()
            .with_context(|| format!("--connect {target}: expected HOST:PORT or rerun+http://HOST:PORT/proxy"))?
            .collect();
        if !addrs.iter().any(|a| std::net::TcpStream::connect_timeout(a, CONNECT_TIMEOUT).is_ok()) {
            bail!(
                "--connect {target}: no viewer answers at {hostport} within {} s (start one with `rerun`, or drop --connect)",
                CONNECT_TIMEOUT.as_secs()
            );
        }
    }
    Ok(out)
}

pub fn open_stream(
    recording_id: &str,
    live: &Live,
    partial: &Path,
    blueprint: rerun::blueprint::Blueprint,
) -> Result<rerun::RecordingStream> {
    use rerun::sink::LogSink;
    let mut sinks: Vec<Box<dyn LogSink>> =
        vec![Box::new(rerun::sink::FileSink::new(partial).with_context(|| format!("{}: cannot create recording", partial.display()))?)];
    if let Some(addr) = &live.serve {
        let (ip, port) = addr.rsplit_once(':').with_context(|| format!("--serve {addr}: expected IP:PORT"))?;
        let port: u16 = port.parse().with_context(|| format!("--serve {addr}: bad port"))?;
        let server = rerun::grpc_server::GrpcServerSink::new(
            ip,
            port,
            rerun::ServerOptions { memory_limit: rerun::MemoryLimit::from_fraction_of_total(0.25), ..Default::default() },
        )
        .with_context(|| format!("--serve {addr}: not an IP:PORT address"))?;
        eprintln!(
            "serving the recording live: on your laptop run `rerun --connect {}` (through `ssh -L {port}:localhost:{port} HOST` if remote)",
            server.uri()
        );
        sinks.push(Box::new(server));
    }
    if let Some(target) = &live.connect {
        let url = if target.contains("://") { target.clone() } else { format!("rerun+http://{target}/proxy") };
        let uri = match url.parse::<rerun::external::re_uri::RedapUri>() {
            Ok(rerun::external::re_uri::RedapUri::Proxy(u)) => u,
            _ => bail!("--connect {target}: expected HOST:PORT or rerun+http://HOST:PORT/proxy"),
        };
        sinks.push(Box::new(rerun::sink::GrpcSink::new(uri)));
    }
    Ok(rerun::RecordingStreamBuilder::new("uniworld").recording_id(recording_id).with_blueprint(blueprint).set_sinks(sinks)?)
}
