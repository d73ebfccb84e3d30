// An independent reader check of reflexd's MCAP files, with the TypeScript MCAP
// library (@mcap/core, what Foxglove's own readers are built on) and JavaScript's
// JSON.parse: every record of the file in order (CRCs checked), every JSON schema
// parsed, every message of every channel decoded, then the same messages through
// the file's summary and indexes. Prints one JSON line of counts; exits 1 at the
// first problem, naming it.
//
//   node check.mjs FILE.mcap [FILE.mcap ...]
import { readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";

const decompressHandlers = {
  zstd: (buffer, decompressedSize) => {
    const out = decompress(buffer, new Uint8Array(Number(decompressedSize)));
    if (out.length !== Number(decompressedSize)) {
      throw new Error(`zstd chunk of ${out.length} bytes, expected ${decompressedSize}`);
    }
    return out;
  },
};
const text = new TextDecoder("utf-8", { fatal: true });

function fail(file, what) {
  console.error(`${file}: ${what}`);
  process.exit(1);
}

function checkSchema(file, schema) {
  if (schema.encoding !== "jsonschema") {
    fail(file, `schema ${schema.name}: encoding ${JSON.stringify(schema.encoding)}, expected "jsonschema"`);
  }
  let parsed;
  try {
    parsed = JSON.parse(text.decode(schema.data));
  } catch (e) {
    fail(file, `schema ${schema.name} does not parse: ${e.message}`);
  }
  if (parsed === null || typeof parsed !== "object" || parsed.type !== "object" ||
      typeof parsed.properties !== "object") {
    fail(file, `schema ${schema.name} is not a JSON Schema of an object with properties`);
  }
}

function decodeMessage(file, channels, msg) {
  const ch = channels.get(msg.channelId);
  if (ch === undefined) fail(file, `message on unknown channel ${msg.channelId}`);
  if (ch.messageEncoding !== "json") fail(file, `${ch.topic}: message encoding ${ch.messageEncoding}`);
  let d;
  try {
    d = JSON.parse(text.decode(msg.data));
  } catch (e) {
    fail(file, `${ch.topic} message ${msg.sequence} at ${msg.logTime} does not parse: ${e.message}`);
  }
  if (d === null || typeof d !== "object" || Array.isArray(d)) {
    fail(file, `${ch.topic} message ${msg.sequence} is not a JSON object`);
  }
  return ch.topic;
}

async function checkFile(file) {
  const bytes = new Uint8Array(await readFile(file));
  // 1. every record, in file order
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(bytes);
  const schemas = new Map();
  const channels = new Map();
  const perTopic = {};
  let messages = 0, attachments = 0, metadata = 0, sawFooter = false;
  for (let rec; (rec = stream.nextRecord()) !== undefined;) {
    switch (rec.type) {
      case "Schema":
        checkSchema(file, rec);
        schemas.set(rec.id, rec);
        break;
      case "Channel":
        if (rec.schemaId !== 0 && !schemas.has(rec.schemaId)) {
          fail(file, `channel ${rec.topic} names schema ${rec.schemaId}, not defined before it`);
        }
        channels.set(rec.id, rec);
        break;
      case "Message": {
        const topic = decodeMessage(file, channels, rec);
        perTopic[topic] = (perTopic[topic] ?? 0) + 1;
        messages += 1;
        break;
      }
      case "Attachment":
        attachments += 1;
        break;
      case "Metadata":
        metadata += 1;
        break;
      case "Footer":
        sawFooter = true;
        break;
      default:
        break;
    }
  }
  if (!stream.done()) fail(file, "the file ends inside a record");
  if (!sawFooter) fail(file, "no footer");
  // 2. through the summary and the chunk and message indexes
  const readable = {
    size: async () => BigInt(bytes.length),
    read: async (offset, length) => bytes.subarray(Number(offset), Number(offset + length)),
  };
  const indexed = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  for (const s of indexed.schemasById.values()) checkSchema(file, s);
  let viaIndex = 0;
  for await (const msg of indexed.readMessages()) {
    decodeMessage(file, indexed.channelsById, msg);
    viaIndex += 1;
  }
  if (viaIndex !== messages) fail(file, `${viaIndex} messages through the indexes, ${messages} in the file`);
  const stats = indexed.statistics;
  if (stats !== undefined && Number(stats.messageCount) !== messages) {
    fail(file, `statistics count ${stats.messageCount} messages, the file holds ${messages}`);
  }
  return { file, schemas: schemas.size, channels: channels.size, messages, attachments, metadata, perTopic };
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node check.mjs FILE.mcap [FILE.mcap ...]");
  process.exit(2);
}
for (const f of files) {
  console.log(JSON.stringify(await checkFile(f)));
}
