// PNG export of uPlot charts, run in the viser client by web/chart_export.py.
//
// window.__omniballCharts.exportPng(titles, filename, heading) finds the uPlot charts whose
// title is in `titles` (in that order), draws each one's canvas, title and legend (series
// colour and label) onto one white canvas and downloads it as `filename`. A chart that is not
// on screen (a closed folder, another tab) is skipped; none found: an alert says so.
(function () {
  "use strict";
  if (window.__omniballCharts) return;

  function findCharts(titles) {
    const roots = Array.from(document.querySelectorAll(".uplot"));
    const byTitle = new Map();
    for (const r of roots) {
      const t = r.querySelector(".u-title");
      if (t && !byTitle.has(t.textContent.trim())) byTitle.set(t.textContent.trim(), r);
    }
    return titles.map(function (t) { return [t, byTitle.get(t)]; }).filter(function (p) { return p[1]; });
  }

  function legend(root) {
    return Array.from(root.querySelectorAll(".u-legend .u-series")).map(function (s) {
      const marker = s.querySelector(".u-marker");
      const label = s.querySelector(".u-label");
      const st = marker ? getComputedStyle(marker) : null;
      const colour = st ? (st.borderColor || st.backgroundColor) : "#000";
      const dashed = st ? st.borderStyle.indexOf("dash") >= 0 : false;
      return { colour: colour, dashed: dashed, label: label ? label.textContent : "" };
    }).filter(function (e, i) { return e.label && i > 0; }); // series 0 is the x axis
  }

  function exportPng(titles, filename, heading) {
    const charts = findCharts(titles);
    if (!charts.length) { window.alert("No chart to export: open the charts first."); return false; }
    const pad = 12, titleH = 22, legendH = 18, headH = 26;
    const parts = charts.map(function (p) {
      const canvas = p[1].querySelector("canvas");
      return { title: p[0], canvas: canvas, legend: legend(p[1]) };
    }).filter(function (p) { return p.canvas && p.canvas.width > 0; });
    const width = Math.max.apply(null, parts.map(function (p) { return p.canvas.width; })) + 2 * pad;
    const out = document.createElement("canvas");
    const ctx = out.getContext("2d");
    ctx.font = "12px system-ui, sans-serif";
    // Legend entries wrap onto as many rows as the widest chart needs.
    for (const p of parts) {
      let x = pad; p.rows = 1;
      for (const e of p.legend) {
        const w = 24 + ctx.measureText(e.label).width;
        if (x + w > width - pad && x > pad) { p.rows += 1; x = pad; }
        x += w;
      }
    }
    let height = headH + pad;
    for (const p of parts) height += titleH + p.canvas.height + legendH * p.rows + pad;
    out.width = width; out.height = height;
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, width, height);
    ctx.fillStyle = "#222"; ctx.font = "bold 16px system-ui, sans-serif";
    ctx.fillText(heading, pad, 20);
    let y = headH + pad;
    for (const p of parts) {
      ctx.fillStyle = "#222"; ctx.font = "bold 14px system-ui, sans-serif";
      ctx.fillText(p.title, pad, y + 15);
      y += titleH;
      ctx.drawImage(p.canvas, pad, y);
      y += p.canvas.height;
      let x = pad;
      ctx.font = "12px system-ui, sans-serif";
      for (const e of p.legend) {
        const w = 24 + ctx.measureText(e.label).width;
        if (x + w > width - pad && x > pad) { y += legendH; x = pad; }
        ctx.fillStyle = e.colour;
        if (e.dashed) { ctx.fillRect(x, y + 8, 4, 3); ctx.fillRect(x + 8, y + 8, 4, 3); } // planned: dashed
        else ctx.fillRect(x, y + 8, 12, 3);
        ctx.fillStyle = "#222"; ctx.fillText(e.label, x + 16, y + 13);
        x += w;
      }
      y += legendH + pad;
    }
    const a = document.createElement("a");
    a.href = out.toDataURL("image/png");
    a.download = filename;
    document.body.appendChild(a);
    a.click();
    a.remove();
    return true;
  }

  window.__omniballCharts = { exportPng: exportPng, findCharts: findCharts };
})();
