// An independent client of lagnet's live view (tests/tooling.rs runs it):
// Foxglove's own client library, offering only the protocol's published
// subprotocol, subscribes to every channel it is advertised and decodes
// every message with Foxglove's ROS 2 CDR reader from the advertised
// ros2msg schema. It prints one JSON object when the server closes or
// nothing arrived for QUIET seconds after the first message.
//
//   node probe.mjs ws://127.0.0.1:8765 [QUIET_S] [MAX_S]
import wsProtocol from "@foxglove/ws-protocol";
import rosmsg from "@foxglove/rosmsg";
import cdr from "@foxglove/rosmsg2-serialization";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;
const [url, quietArg, maxArg] = process.argv.slice(2);
const quietMs = 1000 * Number(quietArg ?? 3);
const maxMs = 1000 * Number(maxArg ?? 120);

const report = {
  subprotocol: null,
  server_name: null,
  channels: [],
  topics: {},
  decode_errors: 0,
  first_error: null,
  time_messages: 0,
  last_time_ns: null,
  errors: [],
  // the server's status messages (warnings, errors such as a refused
  // subscription), in the order they came
  status: [],
};
const bySub = new Map();
let last = Date.now();
let started = false;

function finish(code) {
  // uint64 fields decode as BigInt, float64[] as typed arrays
  const plain = (_k, v) =>
    typeof v === "bigint" ? Number(v) : ArrayBuffer.isView(v) ? Array.from(v) : v;
  process.stdout.write(JSON.stringify(report, plain) + "\n");
  process.exit(code);
}

// keep trying until the server is up (the run may still be starting)
function connect(deadline) {
  const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  ws.on("error", (e) => {
    if (!started && Date.now() < deadline) {
      setTimeout(() => connect(deadline), 200);
    } else {
      report.errors.push(String(e.message ?? e));
      finish(1);
    }
  });
  ws.on("open", () => {
    started = true;
    report.subprotocol = ws.protocol;
  });
  const client = new FoxgloveClient({ ws });
  client.on("serverInfo", (info) => {
    report.server_name = info.name;
  });
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      report.channels.push({
        topic: ch.topic,
        encoding: ch.encoding,
        schema_name: ch.schemaName,
        schema_encoding: ch.schemaEncoding,
      });
      const reader = new cdr.MessageReader(rosmsg.parse(ch.schema, { ros2: true }));
      const id = client.subscribe(ch.id);
      bySub.set(id, { topic: ch.topic, reader });
      report.topics[ch.topic] = { received: 0, first_seq: null, last_seq: null, first: null };
    }
  });
  client.on("message", ({ subscriptionId, data }) => {
    last = Date.now();
    const sub = bySub.get(subscriptionId);
    if (!sub) return;
    const t = report.topics[sub.topic];
    t.received += 1;
    try {
      const msg = sub.reader.readMessage(data);
      const seq = Number(msg.seq);
      if (t.first_seq === null) {
        t.first_seq = seq;
        t.first = msg;
      }
      t.last_seq = seq;
    } catch (e) {
      report.decode_errors += 1;
      report.first_error ??= `${sub.topic}: ${e}`;
    }
  });
  client.on("status", ({ level, message }) => {
    report.status.push({ level, message });
  });
  client.on("time", ({ timestamp }) => {
    report.time_messages += 1;
    report.last_time_ns = String(timestamp);
  });
  // a refused attempt closes too; only the server's close ends the report
  client.on("close", () => {
    if (started) finish(0);
  });
}

// the caller may start the run only now: everything is loaded, and the
// connection is tried every 200 ms from here on
process.stderr.write("probe: loaded\n");
connect(Date.now() + 60000);
setInterval(() => {
  const idle = Date.now() - last;
  if ((started && Object.keys(report.topics).length > 0 && idle > quietMs) || Date.now() - last > maxMs) {
    finish(0);
  }
}, 100);
setTimeout(() => finish(0), maxMs);
