// Runs the Khronos glTF-Validator (npm package gltf-validator) on one .glb and prints its JSON
// report. Usage: node tools/validate_gltf.cjs FILE.glb  (NODE_PATH must reach gltf-validator).
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const file = process.argv[2];
if (!file) {
  console.error("usage: node validate_gltf.cjs FILE.glb");
  process.exit(2);
}
const data = new Uint8Array(fs.readFileSync(file));
validator
  .validateBytes(data, {
    uri: path.basename(file),
    maxIssues: 200,
    // Our files embed everything; refuse to read anything else.
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}`)),
  })
  .then((report) => console.log(JSON.stringify(report, null, 1)))
  .catch((err) => {
    console.error(String(err));
    process.exit(1);
  });
