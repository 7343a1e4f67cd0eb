// Test-only (tests/test_glb_splat.py): the Khronos glTF-Validator's report on a .glb, as JSON on stdout.
import { readFileSync } from 'node:fs';
import validator from 'gltf-validator';

const [file] = process.argv.slice(2);
const report = await validator.validateBytes(new Uint8Array(readFileSync(file)), { maxIssues: 1000 });
process.stdout.write(JSON.stringify({ issues: report.issues, info: report.info }));
