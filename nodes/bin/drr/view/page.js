// drr view: the page's script. Plain JavaScript, no framework, nothing from the network.
//
// The page keeps the tab's whole view state (protocol.rs: ViewState) and sends all of it
// with every change, so the server can drop any request a newer one replaces (latest wins).
// Frames come back as binary messages: a JSON header, then 8- or 16-bit pixels spanning the
// image's range. Window, level and gamma are applied here, through a lookup table, so moving
// those sliders needs no new frame.
//
// Each request carries an id; the page remembers when the input that made it happened
// (the event's timeStamp, on the performance.now() clock) and, when the frame answering it
// is drawn, records the delay. A frame answers every older request too: the delay from the
// oldest of them is the lag (how far the picture trailed the mouse).

"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const DRAG_DEG_PER_PX = 0.5;
  const SPIN_DEG_PER_FRAME = 2;
  const ZOOM_PER_WHEEL_PX = 0.0015;
  const KEEP_SAMPLES = 200;

  let socket = null;
  let state = null; // the view state sent with every request
  let initial = null; // the server's first view, for "reset view"
  let nextId = 1;
  const pending = new Map(); // request id -> input time (ms), in id order
  let shown = null; // {header, pixels}: the frame on screen
  let frames = 0;
  const arrivals = []; // frame arrival times (ms)
  const latencies = []; // input -> its frame drawn (ms)
  const lags = []; // oldest input a frame answers -> the frame drawn (ms)
  const frameMs = []; // the engine's frame time (ms)
  const handled = []; // input event -> this page's handler sending its request (ms)
  let spinning = false;
  let dragging = null; // {x, y} of the last pointer event while a button is down
  let fixedWindow = null; // [lo, hi] in image units, when not automatic
  let errorTimer = 0;

  // ---------------------------------------------------------------- the connection

  function connect() {
    socket = new WebSocket(`ws://${location.host}/ws`);
    socket.binaryType = "arraybuffer";
    socket.onopen = () => setStatus("connected", false);
    socket.onmessage = (e) => {
      if (typeof e.data === "string") {
        notice(JSON.parse(e.data));
      } else {
        frame(e.data);
      }
    };
    socket.onclose = () => {
      setStatus("disconnected from the server; trying again\u2026", true);
      setTimeout(connect, 1000);
    };
  }

  function send(message) {
    if (socket && socket.readyState === WebSocket.OPEN) {
      socket.send(JSON.stringify(message));
    }
  }

  /// Asks for the current state; `inputTime` is when the input that changed it happened.
  function request(inputTime) {
    if (!state || !socket || socket.readyState !== WebSocket.OPEN) {
      return;
    }
    const id = nextId++;
    const now = performance.now();
    pending.set(id, inputTime === undefined ? now : inputTime);
    if (inputTime !== undefined) {
      push(handled, now - inputTime);
    }
    send({ type: "view", id, state });
  }

  function notice(m) {
    switch (m.type) {
      case "hello":
        initial = structuredClone(m.initial);
        // A reconnecting tab keeps its own view.
        if (!state) {
          state = structuredClone(m.initial);
        }
        $("volume").textContent = `${m.volume} \u00b7 ${m.backend} \u00b7 saves go to ${m.save_dir}`;
        deviceList(m.devices);
        showState();
        request();
        break;
      case "plan":
        planList(m);
        break;
      case "status":
        setStatus(m.message, m.busy);
        break;
      case "error":
        showError(m.message);
        if (m.id !== null && m.id !== undefined) {
          pending.delete(m.id);
        }
        break;
      case "warning":
        $("warning").hidden = false;
        $("warning").textContent = m.message;
        break;
      case "saved":
        $("saved").textContent = `saved ${m.path} (${m.what})`;
        break;
    }
  }

  // ---------------------------------------------------------------- frames

  function frame(buffer) {
    const view = new DataView(buffer);
    const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
    if (magic !== "DRRF") {
      showError("the server sent a frame this page cannot read");
      return;
    }
    const headerBytes = view.getUint32(4, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 8, headerBytes)));
    const offset = 8 + headerBytes;
    const n = header.rows * header.cols;
    // Little-endian u16 read in place (every browser platform is little-endian).
    const pixels = header.bits === 16 ? new Uint16Array(buffer, offset, n) : new Uint8Array(buffer, offset, n);
    shown = { header, pixels };
    draw();

    const now = performance.now();
    if (pending.has(header.id)) {
      push(latencies, now - pending.get(header.id));
    }
    let oldest = null;
    for (const [id, t] of pending) {
      if (id > header.id) {
        break;
      }
      if (oldest === null) {
        oldest = t;
      }
      pending.delete(id);
    }
    if (oldest !== null) {
      push(lags, now - oldest);
    }
    frames++;
    push(arrivals, now);
    push(frameMs, header.frame_ms);
    readout();
    if (spinning) {
      state.gantry_deg = wrapDeg(state.gantry_deg + SPIN_DEG_PER_FRAME);
      showState();
      request();
    }
  }

  function push(list, v) {
    list.push(v);
    if (list.length > KEEP_SAMPLES) {
      list.shift();
    }
  }

  /// The window in image units: the frame's range, or the sliders'.
  function currentWindow() {
    if (fixedWindow) {
      return fixedWindow;
    }
    return shown ? shown.header.range : [0, 1];
  }

  function gamma() {
    return Math.pow(10, Number($("gamma").value));
  }

  function draw() {
    if (!shown) {
      return;
    }
    const { header, pixels } = shown;
    const canvas = $("image");
    if (canvas.width !== header.cols || canvas.height !== header.rows) {
      canvas.width = header.cols;
      canvas.height = header.rows;
    }
    // Pixel value -> grey, through the image's range, the window and gamma.
    const top = header.bits === 16 ? 65535 : 255;
    const [r0, r1] = header.range;
    const [lo, hi] = currentWindow();
    const span = hi > lo ? hi - lo : 1;
    const g = 1 / gamma();
    const lut = new Uint8ClampedArray(top + 1);
    for (let p = 0; p <= top; p++) {
      const v = r0 + (p / top) * (r1 - r0);
      const t = Math.min(Math.max((v - lo) / span, 0), 1);
      lut[p] = Math.round(255 * Math.pow(t, g));
    }
    const ctx = canvas.getContext("2d");
    const img = ctx.createImageData(header.cols, header.rows);
    const rgba = img.data;
    for (let i = 0, j = 0; i < pixels.length; i++, j += 4) {
      const v = lut[pixels[i]];
      rgba[j] = v;
      rgba[j + 1] = v;
      rgba[j + 2] = v;
      rgba[j + 3] = 255;
    }
    ctx.putImageData(img, 0, 0);
    $("window").textContent = `${lo.toPrecision(4)} \u2013 ${hi.toPrecision(4)}${fixedWindow ? "" : " (auto)"}`;
    if (!fixedWindow) {
      sliders(header.range);
    }
  }

  // ---------------------------------------------------------------- readouts

  function median(list) {
    if (list.length === 0) {
      return null;
    }
    const s = [...list].sort((a, b) => a - b);
    return s[Math.floor(s.length / 2)];
  }

  function summary(list) {
    if (list.length === 0) {
      return null;
    }
    const s = [...list].sort((a, b) => a - b);
    return {
      n: s.length,
      median: s[Math.floor(s.length / 2)],
      p90: s[Math.min(s.length - 1, Math.floor(s.length * 0.9))],
      max: s[s.length - 1],
    };
  }

  function fps() {
    const now = performance.now();
    return arrivals.filter((t) => now - t <= 1000).length;
  }

  function readout() {
    $("fps").textContent = String(fps());
    if (!shown) {
      return;
    }
    const h = shown.header;
    $("angle").textContent = `gantry ${h.gantry_deg.toFixed(1)}\u00b0, tilt ${h.tilt_deg.toFixed(1)}\u00b0, zoom ${h.zoom.toFixed(2)}`;
    $("frame-ms").textContent = `${h.frame_ms.toFixed(1)} ms on the devices, ${h.render_ms.toFixed(1)} ms per request`;
    const lat = median(latencies);
    const lag = median(lags);
    $("latency").textContent =
      lat === null ? "\u2013" : `${lat.toFixed(0)} ms median (oldest input answered: ${lag.toFixed(0)} ms)`;
    const body = $("shares").tBodies[0];
    body.replaceChildren(
      ...h.shares.map((s) => {
        const tr = document.createElement("tr");
        for (const text of [s.device, s.node, s.ms.toFixed(2), `${(100 * s.share).toFixed(0)}%`]) {
          const td = document.createElement("td");
          td.textContent = text;
          tr.appendChild(td);
        }
        return tr;
      })
    );
  }

  function setStatus(text, busy) {
    const el = $("status");
    el.textContent = text;
    el.classList.toggle("busy", busy);
  }

  function showError(message) {
    const el = $("error");
    el.textContent = message;
    el.hidden = false;
    clearTimeout(errorTimer);
    errorTimer = setTimeout(() => {
      el.hidden = true;
    }, 10000);
  }

  function planList(m) {
    const list = $("plan");
    const items = [`${m.config}`, ...m.parts.map((p, i) => `brick ${i} on ${p.device}: ${p.summary}`)];
    if (m.weights.length > 1) {
      // The bricks are sized by these (measured speeds, or memory): each device's share.
      const total = m.weights.reduce((a, b) => a + b, 0);
      const shares = m.devices.map((d, i) => `${d} ${((100 * m.weights[i]) / total).toFixed(0)}%`);
      items.push(`brick sizes by weight: ${shares.join(", ")}`);
    }
    list.replaceChildren(
      ...items.map((text) => {
        const li = document.createElement("li");
        li.textContent = text;
        return li;
      })
    );
  }

  function deviceList(devices) {
    const box = $("devices");
    box.replaceChildren(
      ...devices.map((d) => {
        const label = document.createElement("label");
        label.className = "row";
        const input = document.createElement("input");
        input.type = "checkbox";
        input.value = String(d.index);
        input.checked = state.devices.includes(d.index);
        input.addEventListener("change", () => {
          state.devices = [...box.querySelectorAll("input:checked")].map((i) => Number(i.value));
          request();
        });
        label.append(input, ` ${d.label}: ${d.name} (${d.platform})`);
        return label;
      })
    );
  }

  // ---------------------------------------------------------------- controls

  function wrapDeg(d) {
    return ((d % 360) + 360) % 360;
  }

  /// Puts the state into the controls.
  function showState() {
    $("model").value = state.model;
    $("step").value = state.step_voxels;
    $("exponential").checked = state.exponential;
    $("policy").value = state.policy;
    $("bits").value = String(state.bits);
    $("rows").value = state.dim[0];
    $("cols").value = state.dim[1];
    $("gantry").value = state.gantry_deg.toFixed(1);
    $("tilt").value = state.tilt_deg.toFixed(1);
    $("zoom").value = state.zoom.toFixed(3);
    for (const input of document.querySelectorAll(".pose")) {
      input.value = state.pose[Number(input.dataset.k)];
    }
  }

  /// The sliders span the image's range (level) and up to twice it (width).
  function sliders(range) {
    const [r0, r1] = range;
    const span = r1 > r0 ? r1 - r0 : 1;
    const level = $("level");
    const width = $("width");
    level.min = r0 - span / 2;
    level.max = r1 + span / 2;
    level.step = span / 1000;
    width.min = span / 1000;
    width.max = 2 * span;
    width.step = span / 1000;
    level.value = (r0 + r1) / 2;
    width.value = span;
  }

  function onWindowSlider() {
    const level = Number($("level").value);
    const width = Number($("width").value);
    fixedWindow = [level - width / 2, level + width / 2];
    $("auto-window").checked = false;
    draw();
  }

  function numberInput(id, set) {
    $(id).addEventListener("change", (e) => {
      set(Number($(id).value));
      request(e.timeStamp);
    });
  }

  function controls() {
    $("auto-window").addEventListener("change", () => {
      fixedWindow = $("auto-window").checked ? null : currentWindow().slice();
      draw();
    });
    $("level").addEventListener("input", onWindowSlider);
    $("width").addEventListener("input", onWindowSlider);
    $("gamma").addEventListener("input", () => {
      $("gamma-value").textContent = gamma().toFixed(2);
      draw();
    });
    $("bits").addEventListener("change", (e) => {
      state.bits = Number($("bits").value);
      request(e.timeStamp);
    });
    $("exponential").addEventListener("change", (e) => {
      state.exponential = $("exponential").checked;
      // The values change scale: follow the new frames' range.
      fixedWindow = null;
      $("auto-window").checked = true;
      request(e.timeStamp);
    });
    $("model").addEventListener("change", (e) => {
      state.model = $("model").value;
      request(e.timeStamp);
    });
    $("policy").addEventListener("change", (e) => {
      state.policy = $("policy").value;
      request(e.timeStamp);
    });
    numberInput("step", (v) => (state.step_voxels = v));
    numberInput("rows", (v) => (state.dim[0] = v));
    numberInput("cols", (v) => (state.dim[1] = v));
    numberInput("gantry", (v) => (state.gantry_deg = v));
    numberInput("tilt", (v) => (state.tilt_deg = v));
    numberInput("zoom", (v) => (state.zoom = v));
    for (const input of document.querySelectorAll(".pose")) {
      input.addEventListener("change", (e) => {
        state.pose[Number(input.dataset.k)] = Number(input.value);
        request(e.timeStamp);
      });
    }
    $("reset").addEventListener("click", (e) => {
      if (!initial) {
        return;
      }
      state.gantry_deg = initial.gantry_deg;
      state.tilt_deg = initial.tilt_deg;
      state.zoom = initial.zoom;
      state.pose = initial.pose.slice();
      showState();
      request(e.timeStamp);
    });
    $("spin").addEventListener("click", (e) => {
      spinning = !spinning;
      $("spin").setAttribute("aria-pressed", String(spinning));
      if (spinning) {
        request(e.timeStamp);
      }
    });
    $("save-png").addEventListener("click", () => {
      send({ type: "save_image", format: "png", window: currentWindow() });
    });
    $("save-npy").addEventListener("click", () => {
      send({ type: "save_image", format: "npy" });
    });
    $("save-scene").addEventListener("click", () => {
      send({ type: "save_scene" });
    });

    const canvas = $("image");
    canvas.addEventListener("pointerdown", (e) => {
      canvas.setPointerCapture(e.pointerId);
      dragging = { x: e.clientX, y: e.clientY };
    });
    canvas.addEventListener("pointermove", (e) => {
      if (!dragging || !state) {
        return;
      }
      const dx = e.clientX - dragging.x;
      const dy = e.clientY - dragging.y;
      dragging = { x: e.clientX, y: e.clientY };
      if (dx === 0 && dy === 0) {
        return;
      }
      state.gantry_deg = wrapDeg(state.gantry_deg + dx * DRAG_DEG_PER_PX);
      state.tilt_deg = Math.min(90, Math.max(-90, state.tilt_deg - dy * DRAG_DEG_PER_PX));
      showState();
      request(e.timeStamp);
    });
    const stop = () => {
      dragging = null;
    };
    canvas.addEventListener("pointerup", stop);
    canvas.addEventListener("pointercancel", stop);
    canvas.addEventListener(
      "wheel",
      (e) => {
        e.preventDefault();
        if (!state) {
          return;
        }
        const z = state.zoom * Math.exp(-e.deltaY * ZOOM_PER_WHEEL_PX);
        state.zoom = Math.min(50, Math.max(0.05, z));
        showState();
        request(e.timeStamp);
      },
      { passive: false }
    );
  }

  // The fps readout falls to 0 when frames stop.
  setInterval(() => {
    $("fps").textContent = String(fps());
  }, 250);

  // For the browser tests, and for people measuring from the console.
  window.drrView = {
    get socket() {
      return socket;
    },
    get state() {
      return state;
    },
    get frames() {
      return frames;
    },
    get header() {
      return shown ? shown.header : null;
    },
    request,
    stats() {
      return {
        frames,
        fps: fps(),
        latency_ms: summary(latencies),
        lag_ms: summary(lags),
        frame_ms: summary(frameMs),
        handled_ms: summary(handled),
      };
    },
    resetStats() {
      for (const list of [arrivals, latencies, lags, frameMs, handled]) {
        list.length = 0;
      }
    },
  };

  controls();
  connect();
})();
