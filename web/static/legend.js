// The colour legend of the replay overlays, drawn over the 3D canvas (web/panels_runs.py).
//
// window.__omniballLegend.show([{label, colour}]) shows a box in the canvas's top-left corner,
// one coloured line per entry; hide() removes it. The entries come from the server (what the
// replay draws and in which colour), never from here.
(function () {
  "use strict";
  if (window.__omniballLegend) return;
  const ID = "omniball-legend";

  function hide() {
    const el = document.getElementById(ID);
    if (el) el.remove();
  }

  function show(entries) {
    hide();
    const canvas = document.querySelector("canvas");
    const host = canvas && canvas.parentElement ? canvas.parentElement : document.body;
    if (getComputedStyle(host).position === "static") host.style.position = "relative";
    const box = document.createElement("div");
    box.id = ID;
    box.setAttribute("role", "note");
    box.setAttribute("aria-label", "replay legend");
    box.style.cssText = "position:absolute;left:10px;top:10px;z-index:5;padding:6px 9px;" +
      "background:rgba(255,255,255,.88);border:1px solid #c8d0d8;border-radius:6px;" +
      "font:12px system-ui,sans-serif;color:#222;pointer-events:none;line-height:1.5";
    for (const e of entries) {
      const row = document.createElement("div");
      const sw = document.createElement("span");
      sw.style.cssText = "display:inline-block;width:22px;height:4px;margin:0 7px 3px 0;" +
        "vertical-align:middle;border-radius:2px;background:" + e.colour;
      row.appendChild(sw);
      row.appendChild(document.createTextNode(e.label));
      box.appendChild(row);
    }
    host.appendChild(box);
  }

  window.__omniballLegend = { show: show, hide: hide };
})();
