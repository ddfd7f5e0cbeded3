// twistcap report: a 3D view of a session on a 2D canvas (no library, no network).
// Data: the JSON in #twistcap-data (see twistcap/report/viewer.py). Camera frame: x right, y down, z forward;
// drawn with up = -y, so the floor is below the subject as in a lab.
(function () {
  "use strict";
  const data = JSON.parse(document.getElementById("twistcap-data").textContent);
  const f32 = (b64) => new Float32Array(Uint8Array.from(atob(b64), (c) => c.charCodeAt(0)).buffer);
  const u8 = (b64) => Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  const T = data.frames, N = data.names.length;
  const markers = f32(data.markers), tracked = u8(data.tracked);
  const palms = {}, truthPalms = {}, flows = {};
  for (const k in data.palms) palms[k] = f32(data.palms[k]);
  for (const k in data.truth_palms) truthPalms[k] = f32(data.truth_palms[k]);
  for (const k in data.flows) {
    const f = data.flows[k];
    const byPos = new Map();
    f.position.forEach((p, i) => byPos.set(p, i));
    flows[k] = { byPos, offsets: f.offsets, start: f32(f.start), delta: f32(f.delta), kept: u8(f.kept),
                 votes: f.votes, frame: f32(f.link_frame), total: f.valid_total };
  }
  const canvas = document.getElementById("view3d"), ctx = canvas.getContext("2d");
  const slider = document.getElementById("slider"), label = document.getElementById("frame-label");
  const play = document.getElementById("play");
  slider.max = String(Math.max(0, T - 1));

  // The scene's centre and size from every finite marker position: the view frames the whole session.
  let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < markers.length; i += 3) {
    if (!isFinite(markers[i]) || !isFinite(markers[i + 2])) continue;
    for (let a = 0; a < 3; a++) { lo[a] = Math.min(lo[a], markers[i + a]); hi[a] = Math.max(hi[a], markers[i + a]); }
  }
  if (!isFinite(lo[0])) { lo = [-0.5, -0.5, 1]; hi = [0.5, 0.5, 2]; }
  const centre = [0, 1, 2].map((a) => 0.5 * (lo[a] + hi[a]));
  const floorY = hi[1] + 0.05;  // y grows downwards: the floor is just below the lowest marker
  let size = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 0.5);
  let yaw = 0.6, pitch = 0.35, zoom = 1.0;

  // Camera frame -> view: centre the scene, up = -y, turn by yaw/pitch, perspective with one focal length for all
  // three axes (equal scales).
  function toView(p) {
    let x = p[0] - centre[0], y = -(p[1] - centre[1]), z = p[2] - centre[2];
    const cy = Math.cos(yaw), sy = Math.sin(yaw);
    [x, z] = [cy * x + sy * z, -sy * x + cy * z];
    const cp = Math.cos(pitch), sp = Math.sin(pitch);
    [y, z] = [cp * y - sp * z, sp * y + cp * z];
    const dist = 2.2 * size / zoom;
    const f = 0.9 * Math.min(canvas.width, canvas.height) / size;
    if (dist + z < 0.1 * dist) return null;  // behind the eye: not drawn
    const s = f * dist / (dist + z);
    return [canvas.width / 2 + s * x, canvas.height / 2 - s * y, z];
  }
  function line(a, b, color, width) {
    if (![...a, ...b].every(isFinite)) return;
    const p = toView(a), q = toView(b);
    if (!p || !q) return;
    ctx.strokeStyle = color; ctx.lineWidth = width || 1;
    ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
  }
  function arrow(a, b, color) {
    line(a, b, color, 1);
    const p = toView(a), q = toView(b);
    if (!p || !q) return;
    const dx = q[0] - p[0], dy = q[1] - p[1], n = Math.hypot(dx, dy);
    if (n < 3) return;
    const ux = dx / n, uy = dy / n, h = Math.min(5, 0.35 * n);
    ctx.beginPath(); ctx.moveTo(q[0], q[1]);
    ctx.lineTo(q[0] - h * ux + 0.5 * h * uy, q[1] - h * uy - 0.5 * h * ux);
    ctx.lineTo(q[0] - h * ux - 0.5 * h * uy, q[1] - h * uy + 0.5 * h * ux);
    ctx.closePath(); ctx.fillStyle = color; ctx.fill();
  }
  const marker = (t, k) => [markers[(t * N + k) * 3], markers[(t * N + k) * 3 + 1], markers[(t * N + k) * 3 + 2]];
  const add = (a, b, s) => [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]];
  function column(R, off, j) { return [R[off + j], R[off + 3 + j], R[off + 6 + j]]; }  // row-major 3x3

  function drawFloor() {
    const step = 0.25, n = Math.ceil(0.75 * size / step);
    for (let i = -n; i <= n; i++) {
      line([centre[0] + i * step, floorY, centre[2] - n * step], [centre[0] + i * step, floorY, centre[2] + n * step], "#e4e4e4");
      line([centre[0] - n * step, floorY, centre[2] + i * step], [centre[0] + n * step, floorY, centre[2] + i * step], "#e4e4e4");
    }
  }
  function drawCamera() {
    const s = 0.08, o = [0, 0, 0], c = [[-s, -0.75 * s, s], [s, -0.75 * s, s], [s, 0.75 * s, s], [-s, 0.75 * s, s]];
    for (let i = 0; i < 4; i++) { line(o, c[i], "#555"); line(c[i], c[(i + 1) % 4], "#555"); }
    const p = toView([0, -0.11, 0]);
    if (!p) return;
    ctx.fillStyle = "#555"; ctx.font = "11px sans-serif"; ctx.fillText("camera", p[0] - 18, p[1]);
  }
  function drawPalm(R, off, origin, color) {
    if (!isFinite(R[off]) || !origin.every(isFinite)) return;
    const half = [0.09, 0.045, 0.015], corners = [];
    for (const sx of [0, 2]) for (const sy of [-1, 1]) for (const sz of [-1, 1]) {
      let p = origin.slice();
      p = add(p, column(R, off, 0), sx * half[0]);
      p = add(p, column(R, off, 1), sy * half[1]);
      p = add(p, column(R, off, 2), sz * half[2]);
      corners.push(p);
    }
    for (const [a, b] of [[0, 1], [0, 2], [1, 3], [2, 3], [4, 5], [4, 6], [5, 7], [6, 7], [0, 4], [1, 5], [2, 6], [3, 7]])
      line(corners[a], corners[b], color, 1.5);
  }
  function drawFlows(t, voteBoxes) {
    for (const link of data.links) {
      const f = flows[link.name];
      if (!f || !f.byPos.has(t)) continue;
      const i = f.byPos.get(t), a = f.offsets[i], b = f.offsets[i + 1];
      for (let r = a; r < b; r++) {
        const s = [f.start[3 * r], f.start[3 * r + 1], f.start[3 * r + 2]];
        const d = [f.delta[3 * r], f.delta[3 * r + 1], f.delta[3 * r + 2]];
        arrow(s, add(s, d, 4), f.kept[r] ? "#1f77ff" : "#999999");
      }
      const mid = add(marker(t, link.from), add(marker(t, link.to), marker(t, link.from), -1), 0.5);
      const colors = ["#d62728", "#2ca02c", "#1f3fbf"];
      for (let j = 0; j < 3; j++) line(mid, add(mid, column(f.frame, 9 * i, j), 0.08), colors[j], 2);
      voteBoxes.push([link.name, f.votes[i], b - a, f.total[i]]);
    }
  }
  function drawVotes(boxes) {
    ctx.font = "11px monospace";
    boxes.forEach(([name, v, shown, total], k) => {
      const x0 = 10, y0 = 16 + 92 * k;
      ctx.fillStyle = "#222"; ctx.fillText(`${name}: ${shown} of ${total} flows`, x0, y0);
      if (v[0] < 0) return;
      const bins = ["+x", "-x", "+y", "-y", "+z", "-z"], top = Math.max(1, ...v);
      bins.forEach((bin, j) => {
        const w = 90 * v[j] / top;
        ctx.fillStyle = j < 2 ? "#d62728" : j < 4 ? "#2ca02c" : "#1f3fbf";
        ctx.fillRect(x0 + 24, y0 + 5 + 11 * j, w, 8);
        ctx.fillStyle = "#222"; ctx.fillText(`${bin}`, x0, y0 + 13 + 11 * j);
        ctx.fillText(String(v[j]), x0 + 28 + w, y0 + 13 + 11 * j);
      });
    });
  }
  function draw() {
    const t = Number(slider.value);
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    drawFloor();
    drawCamera();
    for (const link of data.links) line(marker(t, link.from), marker(t, link.to), "#333", 3);
    for (let k = 0; k < N; k++) {
      const p = marker(t, k);
      if (!p.every(isFinite)) continue;
      const q = toView(p);
      if (!q) continue;
      ctx.fillStyle = tracked[t * N + k] ? "#c0392b" : "#aaa";
      ctx.beginPath(); ctx.arc(q[0], q[1], 5, 0, 2 * Math.PI); ctx.fill();
      ctx.fillStyle = "#333"; ctx.font = "10px sans-serif"; ctx.fillText(data.names[k], q[0] + 7, q[1] - 4);
    }
    for (const link of data.links) {
      if (palms[link.name]) drawPalm(palms[link.name], 9 * t, marker(t, link.to), "#e8890c");
      if (truthPalms[link.name]) drawPalm(truthPalms[link.name], 9 * t, marker(t, link.to), "#2a9d3a");
    }
    const boxes = [];
    drawFlows(t, boxes);
    drawVotes(boxes);
    const rates = data.links.filter((l) => data.twist[l.name]).map((l) => {
      const tw = twist[l.name];
      return `${l.name} ${isFinite(tw.rate[t]) ? tw.rate[t].toFixed(2) : "-"} deg/frame, ${isFinite(tw.twist[t]) ? tw.twist[t].toFixed(1) : "-"} deg`;
    });
    label.textContent = `frame ${data.frame_numbers[t] ?? "-"} (${(data.times[t] ?? 0).toFixed(2)} s)  ${rates.join("   ")}`;
  }
  const twist = {};
  for (const k in data.twist) twist[k] = { twist: f32(data.twist[k].twist), rate: f32(data.twist[k].rate) };

  let playing = false, last = 0;
  function tick(now) {
    if (!playing) return;
    if (now - last >= 1000 / data.fps) {
      last = now;
      slider.value = String((Number(slider.value) + 1) % Math.max(T, 1));
      draw();
    }
    requestAnimationFrame(tick);
  }
  play.addEventListener("click", () => {
    playing = !playing; play.textContent = playing ? "pause" : "play";
    if (playing) requestAnimationFrame(tick);
  });
  slider.addEventListener("input", draw);
  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    yaw += 0.01 * (e.clientX - drag[0]); pitch = Math.max(-1.5, Math.min(1.5, pitch + 0.01 * (e.clientY - drag[1])));
    drag = [e.clientX, e.clientY]; draw();
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); zoom *= e.deltaY < 0 ? 1.1 : 1 / 1.1; draw(); }, { passive: false });
  draw();
  window.twistcapViewer = { ready: true, frames: T, draw };
})();
