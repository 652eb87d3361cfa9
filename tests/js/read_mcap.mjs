// Reads an MCAP file with @mcap/core's McapIndexedReader (the reader Foxglove uses) and checks it.
//
//   node tests/js/read_mcap.mjs FILE.mcap [--vendored DIR]
//
// Checks: every channel has a schema (id != 0, present in the summary), every message is read
// (count per channel == the file's statistics), every JSON message parses, foxglove.* schemas equal
// the @foxglove/schemas package's and every foxglove.* message validates against it (ajv).
// With --vendored DIR, also checks tools/foxglove_schemas/*.json equal the package's.
// Prints a JSON summary on stdout; exits 1 with the problems on stderr if any check fails.
import { open } from "node:fs/promises";
import { readdirSync, readFileSync } from "node:fs";
import { join } from "node:path";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import { createRequire } from "node:module";

const require = createRequire(import.meta.url);
const foxglove = require("@foxglove/schemas/jsonschema");
const Ajv = require("ajv").default ?? require("ajv");
const isEqual = require("fast-deep-equal");

const args = process.argv.slice(2);
const file = args[0];
const vendoredDir = args.includes("--vendored") ? args[args.indexOf("--vendored") + 1] : null;
if (!file) {
  console.error("usage: node read_mcap.mjs FILE.mcap [--vendored DIR]");
  process.exit(2);
}
const problems = [];
const fgByName = new Map(Object.values(foxglove).filter((s) => s && s.title).map((s) => [s.title, s]));
const ajv = new Ajv({ strict: false, allErrors: true });
const validators = new Map();

const handle = await open(file, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    const { bytesRead } = await handle.read(buf, 0, Number(size), Number(offset));
    if (bytesRead !== Number(size)) throw new Error(`short read at ${offset}`);
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
const decoder = new TextDecoder();
const channels = {};
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  if (ch.schemaId === 0 || !schema) problems.push(`channel ${ch.topic} has no schema (schemaId ${ch.schemaId})`);
  channels[ch.topic] = { id, schema: schema?.name ?? null, schemaEncoding: schema?.encoding ?? null,
    messageEncoding: ch.messageEncoding, messages: 0 };
  if (schema && schema.encoding === "jsonschema") {
    let parsed;
    try { parsed = JSON.parse(decoder.decode(schema.data)); } catch (e) { problems.push(`schema ${schema.name}: not JSON`); }
    if (schema.name.startsWith("foxglove.")) {
      const official = fgByName.get(schema.name);
      if (!official) problems.push(`schema ${schema.name}: not in @foxglove/schemas`);
      else if (!isEqual(parsed, official)) problems.push(`schema ${schema.name}: differs from @foxglove/schemas`);
      else if (!validators.has(schema.name)) validators.set(schema.name, ajv.compile(official));
    }
  }
}
let total = 0;
const byId = new Map([...reader.channelsById].map(([id, ch]) => [id, ch]));
for await (const msg of reader.readMessages()) {
  const ch = byId.get(msg.channelId);
  if (!ch) { problems.push(`message on unknown channel ${msg.channelId}`); continue; }
  channels[ch.topic].messages += 1;
  total += 1;
  if (ch.messageEncoding === "json") {
    let obj;
    try { obj = JSON.parse(decoder.decode(msg.data)); } catch (e) { problems.push(`${ch.topic}: message is not JSON`); continue; }
    const schema = reader.schemasById.get(ch.schemaId);
    const validate = schema && validators.get(schema.name);
    if (validate && !validate(obj) && problems.length < 50) {
      problems.push(`${ch.topic}: ${schema.name} invalid: ${ajv.errorsText(validate.errors)}`);
    }
  }
}
const stats = reader.statistics;
if (!stats) problems.push("no statistics record");
else {
  if (Number(stats.messageCount) !== total) problems.push(`read ${total} messages, statistics say ${stats.messageCount}`);
  for (const [id, n] of stats.channelMessageCounts) {
    const ch = byId.get(id);
    if (ch && Number(n) !== channels[ch.topic].messages) problems.push(`${ch.topic}: read ${channels[ch.topic].messages}, statistics say ${n}`);
  }
}
if (vendoredDir) {
  for (const f of readdirSync(vendoredDir).filter((f) => f.endsWith(".json"))) {
    const name = f.replace(/\.json$/, "");
    const official = fgByName.get(name);
    if (!official) problems.push(`vendored ${f}: not in @foxglove/schemas`);
    else if (!isEqual(JSON.parse(readFileSync(join(vendoredDir, f), "utf8")), official)) problems.push(`vendored ${f} differs from @foxglove/schemas`);
  }
}
await handle.close();
const version = JSON.parse(readFileSync(new URL("./node_modules/@foxglove/schemas/package.json", import.meta.url))).version;
console.log(JSON.stringify({ file, reader: "@mcap/core McapIndexedReader", foxgloveSchemas: version,
  messages: total, channels, validated: [...validators.keys()], problems }));
if (problems.length) {
  for (const p of problems) console.error(p);
  process.exit(1);
}
