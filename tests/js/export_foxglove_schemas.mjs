// Refresh tools/foxglove_schemas/ from the installed @foxglove/schemas package:
//   cd tests/js && npm install && node export_foxglove_schemas.mjs
import { writeFileSync } from "node:fs";
import { createRequire } from "node:module";

const require = createRequire(import.meta.url);
const schemas = require("@foxglove/schemas/jsonschema");
for (const name of ["SceneUpdate", "FrameTransforms", "Log"]) {
  const out = new URL(`../../tools/foxglove_schemas/foxglove.${name}.json`, import.meta.url);
  writeFileSync(out, JSON.stringify(schemas[name], null, 2) + "\n");
  console.log(`wrote ${out.pathname}`);
}
