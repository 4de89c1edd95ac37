// Read an MCAP file as Foxglove does and print what decodes, as JSON on stdout.
//
//   node foxglove_decode.mjs NODE_MODULES_DIR FILE.mcap [TOPIC,TOPIC...]
//
// NODE_MODULES_DIR holds @mcap/core, @foxglove/rosmsg, @foxglove/rosmsg2-serialization and
// fzstd (installed outside the repository). Every ros2msg schema is parsed with
// @foxglove/rosmsg's parse(text, {ros2: true}) (Foxglove's parser for ros2msg schemas) and
// every message is decoded with @foxglove/rosmsg2-serialization's MessageReader. Output:
// {complete, schemas: {name: {ok, error}}, channels: {topic: {schema, ok, error, messages,
// decoded, failed, first_failure}}, dump: {topic: [decoded message]}}; a channel is ok when its
// schema parses; dump holds every decoded message of the topics given (typed arrays as arrays).
import { readFileSync } from 'node:fs';
import { createRequire } from 'node:module';
import path from 'node:path';

const [modules, file, dumped] = process.argv.slice(2);
const dump = new Set((dumped ?? '').split(',').filter(Boolean));
const require = createRequire(path.join(path.resolve(modules), 'index.js'));
const { McapStreamReader } = require('@mcap/core');
const { parse } = require('@foxglove/rosmsg');
const { MessageReader } = require('@foxglove/rosmsg2-serialization');
const { decompress } = require('fzstd');

const reader = new McapStreamReader({
  decompressHandlers: { zstd: (buf, size) => decompress(buf, new Uint8Array(Number(size))) },
});
reader.append(readFileSync(file));

const schemas = {};      // id -> {name, ok, error, reader}
const out = { complete: false, schemas: {}, channels: {}, dump: {} };
const channels = {};     // id -> entry of out.channels
for (let rec; (rec = reader.nextRecord()); ) {
  if (rec.type === 'Schema') {
    const entry = { name: rec.name, ok: false, error: null, reader: null };
    try {
      if (rec.encoding !== 'ros2msg') throw new Error(`schema encoding ${rec.encoding}`);
      const text = new TextDecoder().decode(rec.data);
      entry.reader = new MessageReader(parse(text, { ros2: true }));
      entry.ok = true;
    } catch (err) {
      entry.error = String(err.message ?? err);
    }
    schemas[rec.id] = entry;
    out.schemas[rec.name] = { ok: entry.ok, error: entry.error };
  } else if (rec.type === 'Channel') {
    const schema = schemas[rec.schemaId];
    const entry = out.channels[rec.topic] ?? {
      topic: rec.topic, schema: schema?.name ?? null, ok: Boolean(schema?.ok), error: schema?.error ?? null,
      message_encoding: rec.messageEncoding, messages: 0, decoded: 0, failed: 0,
      first_failure: null,
    };
    entry.reader = schema?.reader ?? null;
    channels[rec.id] = entry;
    out.channels[rec.topic] = entry;
  } else if (rec.type === 'Message') {
    const entry = channels[rec.channelId];
    entry.messages += 1;
    try {
      if (!entry.reader) throw new Error('no parsed schema');
      const msg = entry.reader.readMessage(rec.data);
      entry.decoded += 1;
      if (dump.has(entry.topic)) (out.dump[entry.topic] ??= []).push(msg);
    } catch (err) {
      entry.failed += 1;
      entry.first_failure ??= String(err.message ?? err);
    }
  }
}
out.complete = reader.done();
for (const entry of Object.values(out.channels)) {
  delete entry.reader;
  delete entry.topic;
}
const plain = (key, value) => (ArrayBuffer.isView(value) ? Array.from(value)
  : typeof value === 'bigint' ? Number(value) : value);
process.stdout.write(JSON.stringify(out, plain) + '\n');
