// The segment page: plotly charts of the series the video shows, a cursor that follows the
// video's current frame, and the frame's objects. The data is the page's #segment-data JSON.
(function () {
  const data = JSON.parse(document.getElementById("segment-data").textContent);
  const video = document.getElementById("video");
  const plot = document.getElementById("plot");
  const n = data.frame_index.length;
  const frames = data.frame_index;
  const TRUE = "#222222", PRED = "#ff7f0e";

  const traces = [];
  const axes = { x: "y", y: "y2", speed: "y3", gap: "y4" };
  for (const axis of ["x", "y"]) {
    traces.push({ x: frames, y: data.true[axis], name: `true ${axis} acc`, yaxis: axes[axis],
                  mode: "lines", line: { color: TRUE, width: 1.5 } });
    if (data.predicted && data.predicted[axis]) {
      traces.push({ x: frames, y: data.predicted[axis], name: `predicted ${axis} acc`,
                    yaxis: axes[axis], mode: "lines", line: { color: PRED, width: 1.5 } });
    }
  }
  traces.push({ x: frames, y: data.speed_mps, name: "speed", yaxis: "y3", mode: "lines",
                line: { color: "#1f77b4", width: 1.5 } });
  traces.push({ x: frames, y: data.gap_m, name: "front gap", yaxis: "y4", mode: "lines",
                line: { color: "#2ca02c", width: 1.5 } });

  const layout = {
    grid: { rows: 4, columns: 1, pattern: "coupled", roworder: "top to bottom" },
    margin: { l: 60, r: 10, t: 60, b: 40 },
    showlegend: true,
    legend: { orientation: "h", x: 0, y: 1.01, yanchor: "bottom" },
    xaxis: { title: { text: "frame index" }, range: [-0.5, Math.max(n - 0.5, 0.5)] },
    yaxis: { title: { text: "x acc (m/s²)" }, range: [-2, 2], fixedrange: true },
    yaxis2: { title: { text: "y acc (m/s²)" }, range: [-2, 2], fixedrange: true },
    yaxis3: { title: { text: "speed (m/s)" } },
    yaxis4: { title: { text: "gap (m)" } },
    shapes: [{ type: "line", xref: "x", yref: "paper", x0: 0, x1: 0, y0: 0, y1: 1,
               line: { color: "#e00000", width: 1.5 } }],
    hovermode: "x",
  };
  Plotly.newPlot(plot, traces, layout, { responsive: true, displaylogo: false });

  // drivecast simulate's rollouts of this segment: simulated speed and gap over the logged.
  const rolloutBox = document.getElementById("rollouts");
  if (rolloutBox && data.rollouts && data.rollouts.length) {
    const colours = ["#ff7f0e", "#1f77b4", "#2ca02c", "#d62728", "#9467bd", "#8c564b"];
    const models = [...new Set(data.rollouts.map((r) => r.model))];
    const rt = [];
    const drawn = new Set();  // the logged lines: once per event, whichever models drove it
    const named = new Set();  // one legend entry per model
    data.rollouts.forEach((r) => {
      const colour = colours[models.indexOf(r.model) % colours.length];
      const key = `${r.dataset_id}/${r.event}`;
      if (!drawn.has(key)) {
        rt.push({ x: r.frame_index, y: r.logged_speed_mps, name: "logged", yaxis: "y",
                  mode: "lines", line: { color: TRUE, width: 1.5 }, showlegend: !drawn.size });
        rt.push({ x: r.frame_index, y: r.logged_gap_m, name: "logged", yaxis: "y2",
                  mode: "lines", line: { color: TRUE, width: 1.5 }, showlegend: false });
        drawn.add(key);
      }
      const first = !named.has(r.model);
      named.add(r.model);
      rt.push({ x: r.frame_index, y: r.speed_mps, name: r.model, yaxis: "y", mode: "lines",
                line: { color: colour, width: 1.5 }, showlegend: first });
      rt.push({ x: r.frame_index, y: r.gap_m, name: r.model, yaxis: "y2", mode: "lines",
                line: { color: colour, width: 1.5 }, showlegend: false });
    });
    Plotly.newPlot(rolloutBox, rt, {
      grid: { rows: 2, columns: 1, pattern: "coupled", roworder: "top to bottom" },
      margin: { l: 60, r: 10, t: 40, b: 40 },
      legend: { orientation: "h", x: 0, y: 1.02, yanchor: "bottom" },
      xaxis: { title: { text: "frame index" }, range: [-0.5, Math.max(n - 0.5, 0.5)] },
      yaxis: { title: { text: "speed (m/s)" } },
      yaxis2: { title: { text: "gap (m)" } },
      hovermode: "x",
    }, { responsive: true, displaylogo: false });
  }

  const label = document.getElementById("frame-label");
  const objectsFrame = document.getElementById("objects-frame");
  const tbody = document.querySelector("#objects tbody");
  const cell = (tr, text) => { const td = tr.insertCell(); td.textContent = text; return td; };
  function showObjects(i) {
    const rows = data.objects[String(frames[i])] || [];
    tbody.replaceChildren();
    for (const values of rows) {
      const tr = tbody.insertRow();
      const id = values[0];
      const role = id === data.front_id[i] ? "front car" :
                   id === data.paper_front_id[i] ? "paper ray's pick" : "";
      if (role) tr.className = role === "front car" ? "front" : "paper";
      cell(tr, role);
      values.slice(0, data.object_columns).forEach((v) => cell(tr, v === null ? "–" : v));
      const box = values.slice(data.object_columns);
      const none = data.has_boxes ? "not in image" : "–";  // no camera boxes in the store
      cell(tr, box[0] === null ? none : box.map((v) => Math.round(v)).join(", "));
    }
  }

  let shown = -1;
  function show(i) {
    if (i === shown) return;
    shown = i;
    Plotly.relayout(plot, { "shapes[0].x0": frames[i], "shapes[0].x1": frames[i] });
    const t = (data.timestamp_micros[i] - data.timestamp_micros[0]) / 1e6;
    label.textContent = `frame ${frames[i]} of ${n}, t = ${t.toFixed(1)} s`;
    objectsFrame.textContent = String(frames[i]);
    showObjects(i);
  }
  const frameAt = (t) => Math.min(n - 1, Math.max(0, Math.floor(t * data.fps + 1e-6)));
  plot.on("plotly_click", (ev) => {
    const i = frames.indexOf(ev.points[0].x);
    if (i < 0) return;
    if (video) video.currentTime = (i + 0.5) / data.fps;
    show(i);
  });
  show(0);
  if (!video) return;  // a segment without camera images: the plots alone move the cursor
  function tick() { show(frameAt(video.currentTime)); requestAnimationFrame(tick); }
  video.addEventListener("seeked", () => show(frameAt(video.currentTime)));
  requestAnimationFrame(tick);
  // Muted, so browsers let it start by itself.
  video.play().catch(() => {});
})();
