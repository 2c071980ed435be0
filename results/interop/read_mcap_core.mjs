import { McapStreamReader } from "@mcap/core";
import { readFileSync } from "node:fs";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import zstd from "@foxglove/wasm-zstd";
await zstd.isLoaded;
const reader = new McapStreamReader({ validateCrcs: true, decompressHandlers: { zstd: (buf, size) => zstd.decompress(buf, Number(size)) } });
reader.append(readFileSync(process.argv[2]));
const schemas = new Map(), channels = new Map(), counts = new Map(), decoders = new Map();
let rec, first = {};
while ((rec = reader.nextRecord())) {
  if (rec.type === "Schema") schemas.set(rec.id, rec);
  else if (rec.type === "Channel") channels.set(rec.id, rec);
  else if (rec.type === "Message") {
    const ch = channels.get(rec.channelId), sc = schemas.get(ch.schemaId);
    counts.set(ch.topic, (counts.get(ch.topic) ?? 0) + 1);
    if (!(ch.topic in first)) {
      let msg;
      if (ch.messageEncoding === "protobuf") {
        if (!decoders.has(sc.id)) {
          const fds = descriptor.FileDescriptorSet.decode(sc.data);
          decoders.set(sc.id, protobuf.Root.fromDescriptor(fds).lookupType(sc.name));
        }
        msg = decoders.get(sc.id).toObject(decoders.get(sc.id).decode(rec.data), { longs: Number, bytes: String });
        if (msg.data) msg.data = `<${msg.data.length} base64 chars>`;
      } else msg = JSON.parse(new TextDecoder().decode(rec.data));
      first[ch.topic] = { schema: sc.name, encoding: ch.messageEncoding, logTime: new Date(Number(rec.logTime / 1000000n)).toISOString(), msg };
    }
  }
}
for (const [t, n] of [...counts].sort()) console.log(t.padEnd(44), String(n).padStart(3), first[t].schema.padEnd(28), first[t].encoding, first[t].logTime);
console.log(JSON.stringify(first["/tf"].msg.transforms.map(t => [t.parentFrameId, t.childFrameId, t.translation])));
console.log(JSON.stringify(first["/observation/images/agentview/calibration"].msg.K), first["/log"].msg.message);
