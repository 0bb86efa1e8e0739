// Clock-offset handshake with the stage service, off the main thread.
//
// The main thread is busy rendering (tens of milliseconds per frame in software rendering), so a
// pong waits there and its round trip says more about the renderer than about the clocks. A
// worker's event loop is idle: its round trips are the socket's (well under a millisecond on one
// machine). It reports the offset between the stage's CLOCK_MONOTONIC (ms) and the shared epoch
// performance.timeOrigin + performance.now(), which the main thread converts with its own
// timeOrigin. NTP-style: offset = server - (t0 + t1) / 2, keeping the lowest-rtt recent sample.

let ws = null;
let timer = null;
const samples = [];

function connect(url) {
  ws = new WebSocket(url);
  ws.onopen = () => {
    samples.length = 0;
    let n = 0;
    clearInterval(timer);
    timer = setInterval(() => {
      ping();
      if (++n === 20) { clearInterval(timer); timer = setInterval(ping, 1000); }
    }, 50);
  };
  ws.onmessage = (ev) => {
    const t1 = performance.timeOrigin + performance.now();
    const msg = JSON.parse(ev.data);
    if (msg.type !== 'pong') return;
    const rtt = t1 - msg.t;
    samples.push({ rtt, offset: msg.server_ns / 1e6 - (msg.t + rtt / 2) });
    while (samples.length > 30) samples.shift();
    let best = samples[0];
    for (const s of samples) if (s.rtt < best.rtt) best = s;
    postMessage({ offsetEpochMs: best.offset, rttMs: best.rtt, samples: samples.length });
  };
  ws.onclose = () => { clearInterval(timer); setTimeout(() => connect(url), 500); };
  ws.onerror = () => {};
}

function ping() {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: 'ping', t: performance.timeOrigin + performance.now() }));
}

onmessage = (ev) => { if (ev.data && ev.data.url) connect(ev.data.url); };
