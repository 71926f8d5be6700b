#!/usr/bin/env node
// Validates GLB/glTF files with the Khronos glTF validator (npm package `gltf-validator`).
// Usage: node scripts/validate_glb.js FILE.glb [...]
// Finds the package through NODE_PATH or a normal `require` lookup (install it with
// `npm install --prefix DIR gltf-validator` and set NODE_PATH=DIR/node_modules).
// Prints one summary line per file and every message of severity error or warning;
// exits 1 if any file has an error, 2 if the validator cannot be loaded or a file cannot be read.
'use strict';
const fs = require('fs');
const path = require('path');

let validator;
try {
  validator = require('gltf-validator');
} catch (e) {
  console.error('cannot load the gltf-validator package (npm install --prefix DIR gltf-validator; NODE_PATH=DIR/node_modules): ' + e.message);
  process.exit(2);
}

async function validate(file) {
  let data;
  try {
    data = new Uint8Array(fs.readFileSync(file));
  } catch (e) {
    console.error(`${file}: cannot read: ${e.message}`);
    return 2;
  }
  const report = await validator.validateBytes(data, {
    uri: path.basename(file),
    maxIssues: 100,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.join(path.dirname(file), decodeURIComponent(uri)), (err, d) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(d)));
      }),
  });
  const issues = report.issues;
  console.log(`${file}: validator ${report.validatorVersion}: ${issues.numErrors} errors, ${issues.numWarnings} warnings, ${issues.numInfos} infos, ${issues.numHints} hints`);
  for (const m of issues.messages) {
    if (m.severity <= 1) {
      console.log(`  ${m.severity === 0 ? 'ERROR' : 'WARNING'} ${m.code} at ${m.pointer || '-'}: ${m.message}`);
    }
  }
  return issues.numErrors > 0 ? 1 : 0;
}

(async () => {
  const files = process.argv.slice(2);
  if (files.length === 0) {
    console.error('usage: node scripts/validate_glb.js FILE.glb [...]');
    process.exit(2);
  }
  let code = 0;
  for (const f of files) {
    code = Math.max(code, await validate(f));
  }
  process.exit(code);
})();
