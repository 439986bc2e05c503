// cranio-web: the cranio model bundle (face photo -> skull mesh) on onnxruntime-web.
//
//   import { Predictor } from 'cranio-web';
//   const predictor = await Predictor.fromBundle('/models/default/');   // fetch + SHA-256 check + sessions
//   const faces = await predictor.predict(imageBitmapOrCanvas);          // [] when no face
//   faces[0].skull.vertices  // Float32Array [V*3], mm, head frame; faces[0].skull.toBytes('glb')
export { Bundle, urlSource, filesSource } from './bundle.js';
export { Predictor, MERGE_IOU, RECROP_ROLL_DEGREES, MAX_RECROPS, SEX_VALUES } from './predictor.js';
export { Face, Mesh, Pose, resultDict, dumpsResult, rotationMatrix } from './face.js';
export { toRGB, prepare, MAX_SIDE, MAX_PIXELS } from './image.js';
export { toOBJ, toPLY, toGLB, PART_COLOURS, vertexNormals } from './export.js';
export { CranioError, BundleError, ImageError, OptionsError } from './errors.js';
