// Runs Foxglove's own JSON-schema parser on schemas (and sample messages) given on stdin.
//
// Usage: node tools/foxglove_schema_check.js DIR < cases.json > results.json
//   DIR: where tools/run put the npm packages ($venv/share/hil-foxglove):
//     DIR/studio-base/parser-bundle.js  the @foxglove/studio-base bundle file that holds
//                                       mcap-support's parseJsonSchema (used as shipped)
//     DIR/schemas/                      @foxglove/schemas (the control set)
//   stdin: {"cases": [{"name": "...", "schema": {...}, "messages": [{...}, ...]}, ...]}
//          or {"official": true} for the official schemas of @foxglove/schemas
//   stdout: [{"name", "ok", "error", "datatypes": {type: [field names]}}, ...]
//
// The parser is the function Foxglove runs when it opens a channel with schema encoding
// "jsonschema": it is cut out of the shipped bundle verbatim (from its `function` line to
// the next webpack module marker) and evaluated with the one module it uses (base64).
"use strict";
const fs = require("fs");
const path = require("path");

const dir = process.argv[2];
const bundle = fs.readFileSync(path.join(dir, "studio-base", "parser-bundle.js"), "utf8");
const start = bundle.indexOf("function parseJsonSchema(");
if (start < 0) throw new Error("parseJsonSchema not found in the studio-base bundle");
const ends = ["// EXTERNAL MODULE", "// CONCATENATED MODULE"]
  .map((m) => bundle.indexOf(m, start)).filter((i) => i > 0);
const source = bundle.slice(start, Math.min(...ends));
const base64 = {
  length: (s) => Buffer.from(s, "base64").length,
  decode: (s, buf, off) => { const b = Buffer.from(s, "base64"); buf.set(b, off); return b.length; },
};
// eslint-disable-next-line no-new-func
const parseJsonSchema = new Function("base64", `${source}\nreturn parseJsonSchema;`)(base64);

let input = JSON.parse(fs.readFileSync(0, "utf8"));
if (input.official) {
  const all = require(path.join(dir, "schemas", "dist", "jsonschema", "index.js"));
  input = { cases: Object.entries(all).map(([k, schema]) => ({ name: schema.title || k, schema })) };
}
const out = [];
for (const c of input.cases) {
  const r = { name: c.name, ok: false, error: null, datatypes: {}, messages: 0 };
  try {
    const { datatypes, postprocessValue } = parseJsonSchema(c.schema, c.name);
    for (const [t, d] of datatypes) r.datatypes[t] = d.definitions.map((f) => f.name);
    for (const m of c.messages || []) { postprocessValue(JSON.parse(JSON.stringify(m))); r.messages++; }
    r.ok = true;
  } catch (e) {
    r.error = String(e && e.message ? e.message : e);
  }
  out.push(r);
}
process.stdout.write(JSON.stringify(out));
