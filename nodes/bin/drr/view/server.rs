//! The HTTP side: the page (embedded in the binary), and one WebSocket per tab that carries
//! the tab's requests to the render loop and its notices and frames back.

use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

use super::Subject;
use super::protocol::{self, Notice};
use super::session::{Hub, Joined, Ready};

const PAGE_HTML: &str = include_str!("page.html");
const PAGE_JS: &str = include_str!("page.js");
const PAGE_CSS: &str = include_str!("page.css");

/// The page may load only its own script and style and talk only to this server.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
                   img-src 'self' data:; connect-src 'self'";

pub struct App {
    hub: Arc<Hub>,
    subject: Arc<Subject>,
    ready: Ready,
    /// Bound to a loopback address: the WebSocket then answers only pages served as
    /// localhost (no DNS rebinding).
    loopback: bool,
}

impl App {
    pub fn new(hub: Arc<Hub>, subject: Arc<Subject>, ready: Ready, bind: std::net::IpAddr) -> App {
        App {
            hub,
            subject,
            ready,
            loopback: bind.is_loopback(),
        }
    }

    fn hello(&self, tab: u64) -> Notice {
        Notice::Hello {
            tab,
            volume: self.subject.volume_desc.clone(),
            backend: self.ready.backend.clone(),
            devices: self.ready.devices.clone(),
            initial: self.ready.initial.clone(),
            save_dir: self.subject.save_dir.display().to_string(),
        }
    }

    /// Browsers let any page open a WebSocket anywhere: accept only this page's (its Origin
    /// is the host it was served from), and with a loopback bind only as localhost.
    fn check_origin(&self, headers: &HeaderMap) -> Result<(), &'static str> {
        let host = headers
            .get(header::HOST)
            .and_then(|h| h.to_str().ok())
            .ok_or("no Host header")?;
        if self.loopback {
            let name = host.rsplit_once(':').map_or(host, |(n, _)| n);
            if !matches!(name, "127.0.0.1" | "localhost" | "[::1]") {
                return Err("this viewer answers only as localhost");
            }
        }
        match headers.get(header::ORIGIN).map(|o| o.to_str()) {
            // Not a browser: no page to guard against.
            None => Ok(()),
            Some(Ok(o)) if o.strip_prefix("http://") == Some(host) => Ok(()),
            Some(_) => Err("the WebSocket is for the viewer's own page"),
        }
    }
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
            // A rebuilt binary serves a new page: never a stale one from the cache.
            (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
            (
                header::CONTENT_SECURITY_POLICY,
                HeaderValue::from_static(CSP),
            ),
        ],
        body,
    )
        .into_response()
}

pub async fn serve(listener: std::net::TcpListener, app: Arc<App>) -> std::io::Result<()> {
    listener.set_nonblocking(true)?;
    let listener = tokio::net::TcpListener::from_std(listener)?;
    let router = Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", PAGE_HTML) }),
        )
        .route(
            "/page.js",
            get(|| async { asset("text/javascript; charset=utf-8", PAGE_JS) }),
        )
        .route(
            "/page.css",
            get(|| async { asset("text/css; charset=utf-8", PAGE_CSS) }),
        )
        .route("/ws", get(upgrade))
        .with_state(app);
    axum::serve(listener, router).await
}

async fn upgrade(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    if let Err(why) = app.check_origin(&headers) {
        return (StatusCode::FORBIDDEN, why).into_response();
    }
    // Requests are small; a larger message is refused by the socket before it is buffered.
    ws.max_message_size(16 * protocol::MAX_REQUEST_BYTES)
        .on_upgrade(move |socket| tab(socket, app))
}

/// One tab: its requests go to the hub, its notices and frames come back, until it closes.
async fn tab(mut socket: WebSocket, app: Arc<App>) {
    let Joined {
        id,
        mut notices,
        mut frames,
    } = app.hub.join(|id| app.hello(id));
    let devices = app.ready.devices.len();
    let error = |message: String| {
        Some(Message::Text(
            Notice::Error { id: None, message }.to_json().into(),
        ))
    };
    loop {
        let out = tokio::select! {
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Text(text))) => {
                    match protocol::parse(text.as_str(), devices) {
                        Ok(request) => {
                            app.hub.submit(id, request);
                            None
                        }
                        Err(message) => error(message),
                    }
                }
                Some(Ok(Message::Binary(_))) => {
                    error("bad request: binary messages are not requests".into())
                }
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
                // Pings are answered by the socket itself.
                Some(Ok(_)) => None,
            },
            Some(text) = notices.recv() => Some(Message::Text(text.into())),
            changed = frames.changed() => {
                if changed.is_err() {
                    break;
                }
                let frame = frames.borrow_and_update().clone();
                frame.map(Message::Binary)
            }
        };
        if let Some(m) = out {
            if socket.send(m).await.is_err() {
                break;
            }
        }
    }
    app.hub.leave(id);
}
