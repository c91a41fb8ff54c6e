// The pinned E-STOP, injected into the viser client by web/teleop.py (estop_source).
//
// The page prepends `const __OMNIBALL_ESTOP_CFG = {api};` (the API base URL). The button is
// fixed to the viewport, above everything viser draws (panel, tabs, its settings view,
// tooltips, notifications), so it never scrolls away or hides. It sits at the bottom left,
// right of viser's orientation axes, where only the 3D canvas is: viser's notifications are
// at the top left and its panel on the right (on a phone-wide viewport, smaller, in the
// canvas strip left of the panel: see place). A click (or the space bar) POSTs /api/estop
// straight to the API server; if that fails or takes longer than FALLBACK_MS, it clicks the
// viser E-STOP button instead, which stops the robot over viser's own websocket. viser's
// space-bar command stays bound too: either path alone stops the robot.
(function () {
  "use strict";
  const cfg = typeof __OMNIBALL_ESTOP_CFG !== "undefined" ? __OMNIBALL_ESTOP_CFG : {};
  const ID = "omniball-estop";
  const FALLBACK_MS = 1000;
  const previous = window.__omniballEstop;
  if (previous && typeof previous.stop === "function") previous.stop();

  const state = { api: String(cfg.api || ""), presses: 0, lastPath: "", lastError: "", lastMs: null };

  const box = document.createElement("div");
  box.id = ID;
  box.setAttribute("data-omniball-estop", "1");
  box.style.cssText = [
    "position:fixed", "z-index:2147483647", "display:flex", "flex-direction:column-reverse",
    "align-items:flex-start", "gap:4px", "pointer-events:none", "font-family:system-ui,sans-serif",
  ].join(";");
  const button = document.createElement("button");
  button.type = "button";
  button.textContent = "E-STOP";
  // Its own accessible name: "E-STOP" stays the name of viser's button in the panel.
  button.setAttribute("aria-label", "Emergency stop (pinned)");
  button.title = "Stop the robot now (anyone; also the space bar)";
  button.style.cssText = [
    "pointer-events:auto", "border:3px solid #fff",
    "border-radius:12px", "background:#d7263d", "color:#fff", "font-weight:800",
    "letter-spacing:1px", "cursor:pointer", "box-shadow:0 2px 10px rgba(0,0,0,.45)",
  ].join(";");
  const note = document.createElement("div");
  note.setAttribute("role", "status");
  note.style.cssText = [
    "pointer-events:none", "padding:2px 8px", "border-radius:6px", "font-size:12px",
    "background:rgba(0,0,0,.72)", "color:#fff", "display:none",
  ].join(";");
  box.appendChild(button);
  box.appendChild(note);
  // Below NARROW_PX viser's panel covers the right two thirds of the bottom, jog pad included,
  // and its notifications the top: there the button, smaller, goes into the strip of 3D canvas
  // left of the panel, above the orientation axes; wider, to the bottom left as described above.
  const NARROW_PX = 640;
  function place() {
    const narrow = window.innerWidth < NARROW_PX;
    box.style.left = narrow ? "6px" : "88px";
    box.style.bottom = narrow ? "64px" : "16px";
    button.style.minWidth = narrow ? "104px" : "132px";
    button.style.height = narrow ? "56px" : "64px";
    button.style.padding = narrow ? "0 8px" : "0 18px";
    button.style.fontSize = narrow ? "20px" : "24px";
    note.style.maxWidth = narrow ? "110px" : "260px";
  }
  place();

  function show(text, ok) {
    note.textContent = text;
    note.style.display = "block";
    note.style.background = ok ? "rgba(20,110,40,.9)" : "rgba(160,20,30,.92)";
  }

  function clock() {
    return new Date().toLocaleTimeString();
  }

  // viser's own E-STOP button (above the tabs), found by its text; ours is excluded.
  function viserButton() {
    for (const b of document.querySelectorAll("button")) {
      if (!box.contains(b) && (b.textContent || "").trim() === "E-STOP") return b;
    }
    return null;
  }

  function fallback(why) {
    const b = viserButton();
    state.lastError = why;
    if (b) {
      b.click();
      state.lastPath = "viser";
      show("E-stop sent through the page at " + clock() + " (API: " + why + ")", true);
    } else {
      state.lastPath = "none";
      show("E-STOP NOT SENT: " + why + "; press the space bar", false);
    }
  }

  function press() {
    state.presses += 1;
    const t0 = performance.now();
    let settled = false;
    show("stopping…", true);
    const timer = setTimeout(function () {
      if (!settled) {
        settled = true;
        fallback("no answer in " + FALLBACK_MS + " ms");
      }
    }, FALLBACK_MS);
    fetch(state.api + "/api/estop", {
      method: "POST",
      credentials: "include",
      headers: { "Content-Type": "application/json" },
      body: "{}",
    })
      .then(function (r) {
        if (!r.ok) throw new Error("HTTP " + r.status);
        if (settled) return;
        settled = true;
        clearTimeout(timer);
        state.lastPath = "api";
        state.lastError = "";
        state.lastMs = Math.round(performance.now() - t0);
        show("E-stopped at " + clock() + " (" + state.lastMs + " ms)", true);
      })
      .catch(function (err) {
        if (settled) return;
        settled = true;
        clearTimeout(timer);
        fallback(String((err && err.message) || err));
      });
  }

  function typingTarget(ev) {
    const t = ev.target;
    if (!t || !t.tagName) return false;
    const tag = t.tagName.toLowerCase();
    return tag === "input" || tag === "textarea" || tag === "select" || t.isContentEditable;
  }

  function onKeyDown(ev) {
    if (ev.code !== "Space" || ev.repeat || typingTarget(ev)) return;
    press();  // no preventDefault: viser's space-bar command fires as well
  }

  function onClick(ev) {
    ev.preventDefault();
    ev.stopPropagation();
    press();
  }

  // On <body>, outside viser's React root, so no re-render removes it; the maximal z-index puts
  // it above viser's portals (tooltips, modals, notifications). Re-attached if something drops it.
  function attach() {
    if (!box.isConnected) document.body.appendChild(box);
  }

  button.addEventListener("click", onClick);
  window.addEventListener("keydown", onKeyDown, true);
  window.addEventListener("resize", place);
  attach();
  const keeper = setInterval(attach, 1000);

  window.__omniballEstop = {
    state: state,
    element: button,
    press: press,
    stop: function () {
      clearInterval(keeper);
      window.removeEventListener("keydown", onKeyDown, true);
      window.removeEventListener("resize", place);
      box.remove();
    },
  };
})();
