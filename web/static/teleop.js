// Keyboard + gamepad teleop, injected into the viser client by web/teleop.py.
//
// The page prepends `const __OMNIBALL_CFG = {url, scale, enabled};`. While a control is held
// this streams {"vx","vy","wz"} in [-1, 1] (body frame, REP-103: +vx forward, +vy left,
// +wz counter-clockwise) as JSON text at 20 Hz to the jog websocket and sends zeros on
// release; the server stops the robot on its own if nothing arrives for 200 ms.
//
// Keys (hold): I/K forward/back, J/L left/right, U/O rotate left/right. WASD/QE/arrows are
// left to viser's camera. Gamepad (standard mapping): hold LB or RB as dead-man, left stick
// translates, right stick rotates. Everything stops on blur or when the tab is hidden.
(function () {
  "use strict";
  const cfg = typeof __OMNIBALL_CFG !== "undefined" ? __OMNIBALL_CFG : {};
  const previous = window.__omniballTeleop;
  if (previous && typeof previous.stop === "function") previous.stop();

  const KEYS = {
    i: ["vx", 1], k: ["vx", -1], j: ["vy", 1], l: ["vy", -1], u: ["wz", 1], o: ["wz", -1],
  };
  const PERIOD_MS = 50;
  const DEADZONE = 0.12;
  const state = {
    url: cfg.url || "",
    scale: typeof cfg.scale === "number" ? cfg.scale : 0.5,
    enabled: cfg.enabled !== false,
    held: new Set(),
    ws: null,
    connected: false,
    sent: 0,
    zerosPending: 0,
    moving: false,
    last: { vx: 0, vy: 0, wz: 0 },
    source: "none",
    lastError: "",
    retryMs: 500,
    stopped: false,
  };

  function clamp(v) {
    return Math.max(-1, Math.min(1, v));
  }

  function connect() {
    if (state.stopped || !state.url) return;
    let ws;
    try {
      ws = new WebSocket(state.url);
    } catch (err) {
      state.lastError = String(err);
      setTimeout(connect, state.retryMs);
      return;
    }
    state.ws = ws;
    ws.onopen = function () {
      state.connected = true;
      state.retryMs = 500;
    };
    ws.onmessage = function (ev) {
      try {
        const msg = JSON.parse(ev.data);
        if (msg && msg.ok === false) state.lastError = String(msg.error || "refused");
        else if (msg && msg.ok === true) state.lastError = "";
      } catch (_err) {
        // Non-JSON replies are ignored.
      }
    };
    ws.onclose = function () {
      state.connected = false;
      state.ws = null;
      if (state.stopped) return;
      setTimeout(connect, state.retryMs);
      state.retryMs = Math.min(state.retryMs * 2, 5000);
    };
    ws.onerror = function () {
      state.lastError = "jog socket error";
    };
  }

  function send(cmd) {
    const ws = state.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN) return false;
    ws.send(JSON.stringify(cmd));
    state.sent += 1;
    return true;
  }

  function typingTarget(ev) {
    const t = ev.target;
    if (!t || !t.tagName) return false;
    const tag = t.tagName.toLowerCase();
    return tag === "input" || tag === "textarea" || tag === "select" || t.isContentEditable;
  }

  function onKeyDown(ev) {
    const key = (ev.key || "").toLowerCase();
    if (!(key in KEYS) || ev.ctrlKey || ev.metaKey || ev.altKey || typingTarget(ev)) return;
    state.held.add(key);
    ev.preventDefault();
  }

  function onKeyUp(ev) {
    const key = (ev.key || "").toLowerCase();
    if (key in KEYS) state.held.delete(key);
  }

  function releaseAll() {
    // Zeros go out only if something was being sent: an idle page never talks to the server.
    if (state.held.size > 0 || state.moving) state.zerosPending = 3;
    state.held.clear();
  }

  function onVisibility() {
    if (document.visibilityState !== "visible") releaseAll();
  }

  function deadzone(v) {
    return Math.abs(v) < DEADZONE ? 0 : (v - Math.sign(v) * DEADZONE) / (1 - DEADZONE);
  }

  function readGamepad() {
    if (!navigator.getGamepads) return null;
    const pads = navigator.getGamepads();
    for (const pad of pads) {
      if (!pad || !pad.connected) continue;
      const b = pad.buttons;
      const deadman = (b[4] && b[4].pressed) || (b[5] && b[5].pressed);
      if (!deadman) return null;
      const ax = pad.axes;
      return {
        vx: -deadzone(ax[1] || 0),
        vy: -deadzone(ax[0] || 0),
        wz: -deadzone(ax[2] || 0),
      };
    }
    return null;
  }

  function command() {
    if (state.held.size > 0) {
      const cmd = { vx: 0, vy: 0, wz: 0 };
      for (const key of state.held) {
        const [axis, sign] = KEYS[key];
        cmd[axis] += sign;
      }
      state.source = "keyboard";
      return cmd;
    }
    const pad = readGamepad();
    if (pad) {
      state.source = "gamepad";
      return pad;
    }
    state.source = "none";
    return null;
  }

  function tick() {
    const cmd = state.enabled ? command() : null;
    if (cmd) {
      const s = state.scale;
      const out = { vx: clamp(cmd.vx * s), vy: clamp(cmd.vy * s), wz: clamp(cmd.wz * s) };
      state.last = out;
      send(out);
      echoToPads(out);
      state.moving = true;
      state.zerosPending = 3;
      return;
    }
    state.moving = false;
    if (state.zerosPending > 0) {
      state.last = { vx: 0, vy: 0, wz: 0 };
      if (send(state.last)) state.zerosPending -= 1;
      echoToPads(null);
    }
  }

  function postToPads() {
    const msg = { omniball: "config", scale: state.scale, enabled: state.enabled };
    document.querySelectorAll("iframe[data-omniball-pad]").forEach(function (f) {
      if (f.contentWindow) f.contentWindow.postMessage(msg, "*");
    });
  }

  // The pad shows what the keyboard or gamepad is sending (null: stopped).
  function echoToPads(cmd) {
    const msg = { omniball: "echo", source: state.source, cmd: cmd };
    document.querySelectorAll("iframe[data-omniball-pad]").forEach(function (f) {
      if (f.contentWindow) f.contentWindow.postMessage(msg, "*");
    });
  }

  function onMessage(ev) {
    if (ev.data && ev.data.omniball === "pad-ready") postToPads();
  }

  window.addEventListener("keydown", onKeyDown, true);
  window.addEventListener("keyup", onKeyUp, true);
  window.addEventListener("blur", releaseAll);
  window.addEventListener("message", onMessage);
  document.addEventListener("visibilitychange", onVisibility);
  const timer = setInterval(tick, PERIOD_MS);
  connect();

  window.__omniballTeleop = {
    state: state,
    setScale: function (s) {
      state.scale = clamp(Math.abs(Number(s) || 0));
      postToPads();
    },
    setEnabled: function (on) {
      state.enabled = !!on;
      if (!state.enabled) releaseAll();
      postToPads();
    },
    stop: function () {
      releaseAll();
      tick();
      state.stopped = true;
      clearInterval(timer);
      window.removeEventListener("keydown", onKeyDown, true);
      window.removeEventListener("keyup", onKeyUp, true);
      window.removeEventListener("blur", releaseAll);
      window.removeEventListener("message", onMessage);
      document.removeEventListener("visibilitychange", onVisibility);
      if (state.ws) state.ws.close();
    },
  };
  postToPads();
})();
