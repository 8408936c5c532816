// Run a gaussianbev model.onnx with onnxruntime-node (CPU), from Node.js: no Python anywhere.
//
//   node run_model.js MODEL.onnx INPUT_DIR OUTPUT_DIR
//
// INPUT_DIR holds one preprocessed frame as raw little-endian float32 files (images.f32, K.f32,
// cam2ego.f32) and inputs.json giving their shapes, e.g. {"images": [6, 3, 112, 240], "K": [6, 3, 3],
// "cam2ego": [6, 4, 4]}: the layout and the preprocessing are docs/deployment.md's ("Outside Python").
// OUTPUT_DIR gets seg.f32, center.f32, offset.f32 (the logits) and outputs.json with their shapes.
'use strict';

const fs = require('fs');
const path = require('path');
const ort = require('onnxruntime-node');

const INPUTS = ['images', 'K', 'cam2ego'];
const OUTPUTS = ['seg', 'center', 'offset'];

function readFloat32(file, shape) {
  const buf = fs.readFileSync(file);
  const count = shape.reduce((a, b) => a * b, 1);
  if (buf.length !== 4 * count) {
    throw new Error(`${file}: ${buf.length} bytes, but shape [${shape}] needs ${4 * count}`);
  }
  // copy into an aligned buffer: a Buffer's byteOffset need not be a multiple of 4
  const data = new Float32Array(count);
  new Uint8Array(data.buffer).set(buf);
  return new ort.Tensor('float32', data, shape);
}

async function main(argv) {
  if (argv.length !== 3) {
    console.error('usage: node run_model.js MODEL.onnx INPUT_DIR OUTPUT_DIR');
    return 2;
  }
  const [modelPath, inputDir, outputDir] = argv;
  const shapes = JSON.parse(fs.readFileSync(path.join(inputDir, 'inputs.json'), 'utf8'));
  const feeds = {};
  for (const name of INPUTS) {
    if (!shapes[name]) throw new Error(`${path.join(inputDir, 'inputs.json')}: no shape for input '${name}'`);
    feeds[name] = readFloat32(path.join(inputDir, `${name}.f32`), shapes[name]);
  }
  const session = await ort.InferenceSession.create(modelPath, { executionProviders: ['cpu'] });
  const t0 = process.hrtime.bigint();
  const results = await session.run(feeds, OUTPUTS);
  const ms = Number(process.hrtime.bigint() - t0) / 1e6;
  fs.mkdirSync(outputDir, { recursive: true });
  const outShapes = {};
  for (const name of OUTPUTS) {
    const t = results[name];
    fs.writeFileSync(path.join(outputDir, `${name}.f32`), Buffer.from(t.data.buffer, t.data.byteOffset, t.data.byteLength));
    outShapes[name] = t.dims;
  }
  fs.writeFileSync(path.join(outputDir, 'outputs.json'), JSON.stringify(outShapes) + '\n');
  console.log(`${modelPath}: ${OUTPUTS.map((n) => `${n} [${outShapes[n]}]`).join(', ')} in ${ms.toFixed(1)} ms ` +
              `(onnxruntime-node ${require('onnxruntime-node/package.json').version})`);
  return 0;
}

main(process.argv.slice(2)).then((code) => { process.exitCode = code; }, (err) => {
  console.error(`error: ${err.message.split('\n')[0]}`);
  process.exitCode = 1;
});
