//! The live view's front door: the port clients connect to, in front of
//! the `foxglove` crate's server (which listens on loopback only).
//!
//! The crate's server speaks the Foxglove WebSocket protocol under the
//! subprotocol names `foxglove.sdk.v1` / `foxglove.sdk.v1.1` and refuses a
//! client that offers only the protocol's published name,
//! `foxglove.websocket.v1` (Lichtblick, older Foxglove Studio releases,
//! the `@foxglove/ws-protocol` client library), with HTTP 400. The
//! messages lagnet's live view sends (server info, channel advertisements
//! with inline schemas, message data, time) are the same bytes under both
//! names, so the front reads the client's upgrade request, and when the
//! client offers `foxglove.websocket.v1` and neither `foxglove.sdk.v1`
//! name, asks the server for `foxglove.sdk.v1` and answers the client with
//! the name it offered. Everything after the handshake is copied as it is,
//! both ways. A client that offers an sdk name passes unchanged.

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// The protocol's published subprotocol name.
pub const WEBSOCKET_V1: &str = "foxglove.websocket.v1";
/// The names the `foxglove` crate's server accepts.
const SDK_V1: &str = "foxglove.sdk.v1";
const SDK_V1_1: &str = "foxglove.sdk.v1.1";

/// Largest HTTP head (request or response) the front reads.
const MAX_HEAD: usize = 16 * 1024;

/// How long a client may take to send its upgrade request (s).
const HANDSHAKE_S: u64 = 10;

/// The subprotocols a head offers (every `Sec-WebSocket-Protocol` line,
/// comma-separated values, trimmed).
pub fn offered(head: &str) -> Vec<String> {
    head.split("\r\n")
        .filter_map(|l| l.split_once(':'))
        .filter(|(k, _)| k.trim().eq_ignore_ascii_case("sec-websocket-protocol"))
        .flat_map(|(_, v)| v.split(',').map(|p| p.trim().to_string()))
        .filter(|p| !p.is_empty())
        .collect()
}

/// `head` with its `Sec-WebSocket-Protocol` lines replaced by one line
/// naming `proto` (the head's other lines, and their order, kept).
pub fn with_protocol(head: &str, proto: &str) -> String {
    let mut out = String::with_capacity(head.len());
    let mut put = false;
    for line in head.split("\r\n") {
        let is_proto = line
            .split_once(':')
            .is_some_and(|(k, _)| k.trim().eq_ignore_ascii_case("sec-websocket-protocol"));
        if is_proto {
            if !put {
                out.push_str("Sec-WebSocket-Protocol: ");
                out.push_str(proto);
                out.push_str("\r\n");
                put = true;
            }
            continue;
        }
        if line.is_empty() {
            // the head's end (its last two CRLFs are split into empties)
            continue;
        }
        out.push_str(line);
        out.push_str("\r\n");
    }
    out.push_str("\r\n");
    out
}

/// Does a client that offers `protos` need the name translated?
pub fn translates(protos: &[String]) -> bool {
    protos.iter().any(|p| p == WEBSOCKET_V1) && !protos.iter().any(|p| p == SDK_V1 || p == SDK_V1_1)
}

/// Read an HTTP head (through the blank line); the bytes read past it
/// are returned too. `None`: the peer closed, or the head is too large.
async fn read_head(s: &mut TcpStream) -> std::io::Result<Option<(String, Vec<u8>)>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(i + 4);
            return Ok(String::from_utf8(buf).ok().map(|h| (h, rest)));
        }
        if buf.len() > MAX_HEAD {
            return Ok(None);
        }
        let n = s.read(&mut chunk).await?;
        if n == 0 {
            return Ok(None);
        }
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// One client: the handshake (translated if need be), then a copy both ways.
async fn serve(mut client: TcpStream, inner: std::net::SocketAddr) -> std::io::Result<()> {
    let _ = client.set_nodelay(true);
    let got = tokio::time::timeout(
        std::time::Duration::from_secs(HANDSHAKE_S),
        read_head(&mut client),
    )
    .await;
    let Ok(Some((head, rest))) = got.unwrap_or(Ok(None)) else {
        return Ok(());
    };
    let translate = translates(&offered(&head));
    let head = if translate {
        with_protocol(&head, SDK_V1)
    } else {
        head
    };
    let mut server = TcpStream::connect(inner).await?;
    let _ = server.set_nodelay(true);
    server.write_all(head.as_bytes()).await?;
    server.write_all(&rest).await?;
    if translate {
        let Some((resp, rest)) = read_head(&mut server).await? else {
            return Ok(());
        };
        // the server chose sdk.v1 for this client; the client hears the
        // name it offered
        let resp = if offered(&resp).iter().any(|p| p == SDK_V1) {
            with_protocol(&resp, WEBSOCKET_V1)
        } else {
            resp
        };
        client.write_all(resp.as_bytes()).await?;
        client.write_all(&rest).await?;
    }
    tokio::io::copy_bidirectional(&mut client, &mut server).await?;
    Ok(())
}

/// Accept clients on `public` for the server on `inner`, until aborted.
pub async fn run(public: TcpListener, inner: std::net::SocketAddr) {
    while let Ok((c, _)) = public.accept().await {
        tokio::spawn(async move {
            // a client gone mid-way is the client's business
            let _ = serve(c, inner).await;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const REQ: &str = "GET / HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nsec-websocket-protocol: foxglove.websocket.v1\r\nSec-WebSocket-Version: 13\r\n\r\n";

    #[test]
    fn a_websocket_v1_client_is_asked_for_as_sdk_v1_and_others_pass() {
        assert_eq!(offered(REQ), vec![WEBSOCKET_V1.to_string()]);
        assert!(translates(&offered(REQ)));
        let out = with_protocol(REQ, SDK_V1);
        assert_eq!(offered(&out), vec![SDK_V1.to_string()]);
        assert!(out.ends_with("\r\n\r\n"));
        assert!(out.contains("Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"));
        assert_eq!(out.matches("\r\n").count(), REQ.matches("\r\n").count());
        // an sdk name anywhere in the offer: the server picks, untouched
        let both = "GET / HTTP/1.1\r\nSec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1\r\n\r\n";
        assert!(!translates(&offered(both)));
        // two header lines count as one list
        let split = "GET / HTTP/1.1\r\nSec-WebSocket-Protocol: x\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n";
        assert_eq!(offered(split).len(), 2);
        assert!(translates(&offered(split)));
        assert_eq!(
            offered(&with_protocol(split, SDK_V1)),
            vec![SDK_V1.to_string()]
        );
        // none offered: not ours to fix (the server answers 400)
        assert!(!translates(&offered("GET / HTTP/1.1\r\n\r\n")));
    }
}
