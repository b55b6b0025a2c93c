#!/usr/bin/env node
// Validate glTF/GLB files with the Khronos glTF validator (npm gltf-validator).
// Usage: node validate_gltf.cjs FILE [FILE ...]
// Prints one JSON array of {file, numErrors, numWarnings, numInfos, numHints, messages}
// on stdout (messages: errors and warnings only); exits 0 unless a file could not be read.
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

async function validate(file) {
  const bytes = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 0, // no limit
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, data) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(data)));
      }),
  });
  const issues = report.issues;
  return {
    file,
    validatorVersion: report.validatorVersion,
    numErrors: issues.numErrors,
    numWarnings: issues.numWarnings,
    numInfos: issues.numInfos,
    numHints: issues.numHints,
    messages: issues.messages.filter((m) => m.severity <= 1),
    infos: issues.messages.filter((m) => m.severity > 1).map((m) => m.code),
  };
}

(async () => {
  const files = process.argv.slice(2);
  if (!files.length) {
    console.error("usage: node validate_gltf.cjs FILE [FILE ...]");
    process.exit(2);
  }
  const out = [];
  for (const f of files) out.push(await validate(f));
  process.stdout.write(JSON.stringify(out, null, 1) + "\n");
})().catch((err) => {
  console.error(String(err && err.stack ? err.stack : err));
  process.exit(1);
});
