// Validate the .glb files named on the command line with the Khronos glTF validator.
// Prints one JSON report per file, one per line:
//   {"uri", "numErrors", "numWarnings", "numInfos", "numHints", "messages": [...]}
// Exit status: 0 when no file has errors, 1 when one has, 2 on a usage error.
import { readFile } from "node:fs/promises";

import validator from "gltf-validator";

async function report(path) {
  try {
    const bytes = new Uint8Array(await readFile(path));
    const result = await validator.validateBytes(bytes, {
      uri: path,
      format: "glb",
      maxIssues: 0,
      writeTimestamp: false,
    });
    const { numErrors, numWarnings, numInfos, numHints, messages } = result.issues;
    return { uri: path, numErrors, numWarnings, numInfos, numHints, messages };
  } catch (error) {
    // an unreadable file or one the validator cannot even parse is one error, not a crash
    const message = { code: "UNREADABLE", message: String(error), severity: 0, pointer: "" };
    return { uri: path, numErrors: 1, numWarnings: 0, numInfos: 0, numHints: 0, messages: [message] };
  }
}

const paths = process.argv.slice(2);
if (paths.length === 0) {
  console.error("usage: node validate.mjs FILE.glb [FILE.glb ...]");
  process.exit(2);
}
let failed = false;
for (const path of paths) {
  const result = await report(path);
  failed ||= result.numErrors > 0;
  console.log(JSON.stringify(result));
}
process.exit(failed ? 1 : 0);
