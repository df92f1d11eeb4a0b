// Validate a .glb or .gltf file with the Khronos glTF validator; print its report as JSON.
// Usage: node tests/gltf/validate.js FILE   (needs `npm ci` in tests/gltf; `make test` runs it)
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const file = process.argv[2];
const data = new Uint8Array(fs.readFileSync(file));
validator
  .validateBytes(data, {
    uri: path.basename(file),
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.join(path.dirname(file), decodeURIComponent(uri)), (error, bytes) =>
          error ? reject(error.toString()) : resolve(new Uint8Array(bytes)),
        );
      }),
  })
  .then((report) => console.log(JSON.stringify(report)))
  .catch((error) => {
    console.error(`validator failed: ${error}`);
    process.exit(1);
  });
