// The keyboard-shortcut help overlay, injected into the viser client by web/shortcuts.py.
//
// The page prepends `const __OMNIBALL_HELP = "<tables>";`. The `?` key (outside text fields)
// toggles the overlay, Esc or a click outside closes it; the page's "Keyboard shortcuts"
// button opens it through window.__omniballHelp.open().
(function () {
  "use strict";
  const body = typeof __OMNIBALL_HELP !== "undefined" ? __OMNIBALL_HELP : "";
  const ID = "omniball-help";
  const prev = window.__omniballHelp;
  if (prev && typeof prev.dispose === "function") prev.dispose();

  function close() { const el = document.getElementById(ID); if (el) el.remove(); }
  function isOpen() { return !!document.getElementById(ID); }

  function open() {
    close();
    const back = document.createElement("div");
    back.id = ID;
    back.style.cssText = "position:fixed;inset:0;z-index:10000;background:rgba(0,0,0,.35);" +
      "display:flex;align-items:center;justify-content:center";
    const box = document.createElement("div");
    box.setAttribute("role", "dialog");
    box.setAttribute("aria-label", "Keyboard shortcuts");
    box.style.cssText = "background:#fff;color:#222;border-radius:8px;padding:14px 18px;" +
      "max-width:min(560px,92vw);max-height:88vh;overflow:auto;font:13px system-ui,sans-serif;" +
      "box-shadow:0 6px 24px rgba(0,0,0,.3)";
    box.innerHTML = "<h3 style='margin:0 0 6px'>Keyboard shortcuts</h3>" + body +
      "<p style='color:#666;margin:10px 0 0'>Press ? or Esc to close.</p>";
    const style = document.createElement("style");
    style.textContent = "#" + ID + " h4{margin:10px 0 3px}#" + ID + " td{padding:2px 10px 2px 0;" +
      "vertical-align:top}#" + ID + " kbd{font:12px ui-monospace,monospace;background:#eef1f4;" +
      "border:1px solid #c8d0d8;border-radius:4px;padding:1px 5px;white-space:nowrap}";
    box.prepend(style);
    back.appendChild(box);
    back.addEventListener("click", function (ev) { if (ev.target === back) close(); });
    document.body.appendChild(back);
  }

  function typing(t) {
    return t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.isContentEditable);
  }

  function onKey(ev) {
    if (ev.key === "?" && !typing(ev.target)) {
      if (isOpen()) close(); else open();
      ev.preventDefault();
    } else if (ev.key === "Escape" && isOpen()) {
      close();
    }
  }
  document.addEventListener("keydown", onKey);

  window.__omniballHelp = {
    open: open, close: close, isOpen: isOpen,
    dispose: function () { document.removeEventListener("keydown", onKey); close(); },
  };
})();
