// Mesh files in the Python runtime's layouts (sdk/cranio/mesh.py): OBJ with one object per part and
// vertex normals, binary little-endian PLY with per-vertex normals and part label, glTF 2.0 binary with one node per part
// (positions in mm under a root node scaled to metres). Numbers are written so they read back as the
// same float32 values; the bytes of text files need not equal Python's (the parity contract is on values).

/** Part colours (linear RGB) shared with mesh.py PART_COLOURS. */
export const PART_COLOURS = {
  cranium: [0.91, 0.87, 0.78], mandible: [0.84, 0.78, 0.66], upper_teeth: [1.0, 1.0, 0.94], lower_teeth: [0.97, 0.97, 0.88],
};
const DEFAULT_COLOUR = [0.9, 0.9, 0.9];

/** (name, triangle indices) per part that has triangles; a triangle's part is that of its first vertex. */
export function partGroups(mesh) {
  const nf = mesh.faces.length / 3;
  if (!mesh.parts || !mesh.partNames.length) return [['skull', Uint32Array.from({ length: nf }, (_, i) => i)]];
  const buckets = mesh.partNames.map(() => []);
  for (let t = 0; t < nf; t++) {
    const label = mesh.parts[mesh.faces[3 * t]];
    if (label < buckets.length) buckets[label].push(t);
  }
  return mesh.partNames.map((name, i) => [name, Uint32Array.from(buckets[i])]).filter(([, sel]) => sel.length);
}

/** @returns {Uint8Array} */
export function toOBJ(mesh) {
  const lines = ["# cranio skull mesh, millimetres, head frame (+x subject's left, +y up, +z anterior)"];
  const v = mesh.vertices;
  // a float32 read as a double prints as the shortest string that reads back as that double, hence that float32
  for (let i = 0; i < v.length; i += 3) lines.push(`v ${v[i]} ${v[i + 1]} ${v[i + 2]}`);
  // one vertex normal per vertex, same index as its vertex (viewers shade smoothly)
  const vn = vertexNormals(mesh.vertices, mesh.faces);
  for (let i = 0; i < vn.length; i += 3) lines.push(`vn ${vn[i]} ${vn[i + 1]} ${vn[i + 2]}`);
  const f = mesh.faces;
  for (const [name, sel] of partGroups(mesh)) {
    lines.push(`o ${name}`);
    for (const t of sel) {
      const a = f[3 * t] + 1, b = f[3 * t + 1] + 1, c = f[3 * t + 2] + 1;
      lines.push(`f ${a}//${a} ${b}//${b} ${c}//${c}`);
    }
  }
  return new TextEncoder().encode(lines.join('\n') + '\n');
}

/** @returns {Uint8Array} */
export function toPLY(mesh) {
  const nv = mesh.vertices.length / 3;
  const nf = mesh.faces.length / 3;
  const hasParts = !!mesh.parts;
  const head = ['ply', 'format binary_little_endian 1.0', 'comment cranio skull mesh, millimetres, head frame'];
  if (hasParts) head.push('comment part labels: ' + mesh.partNames.map((n, i) => `${i}=${n}`).join(' '));
  head.push(`element vertex ${nv}`, 'property float x', 'property float y', 'property float z',
    'property float nx', 'property float ny', 'property float nz');
  if (hasParts) head.push('property uchar part');
  head.push(`element face ${nf}`, 'property list uchar uint vertex_indices', 'end_header');
  const header = new TextEncoder().encode(head.join('\n') + '\n');
  const vn = vertexNormals(mesh.vertices, mesh.faces);
  const vstride = 24 + (hasParts ? 1 : 0);
  const out = new Uint8Array(header.length + nv * vstride + nf * 13);
  out.set(header);
  const dv = new DataView(out.buffer);
  let o = header.length;
  for (let i = 0; i < nv; i++, o += vstride) {
    dv.setFloat32(o, mesh.vertices[3 * i], true);
    dv.setFloat32(o + 4, mesh.vertices[3 * i + 1], true);
    dv.setFloat32(o + 8, mesh.vertices[3 * i + 2], true);
    for (let k = 0; k < 3; k++) dv.setFloat32(o + 12 + 4 * k, vn[3 * i + k], true);
    if (hasParts) dv.setUint8(o + 24, mesh.parts[i]);
  }
  for (let t = 0; t < nf; t++, o += 13) {
    dv.setUint8(o, 3);
    for (let k = 0; k < 3; k++) dv.setUint32(o + 1 + 4 * k, mesh.faces[3 * t + k], true);
  }
  return out;
}

/** Area-weighted vertex normals, summed in mesh.py _vertex_normals' order (float64, corner by corner);
 * [0, 0, 1] for lone vertices. */
export function vertexNormals(vertices, faces) {
  const nv = vertices.length / 3;
  const nf = faces.length / 3;
  const fn = new Float64Array(nf * 3);
  for (let t = 0; t < nf; t++) {
    const a = 3 * faces[3 * t], b = 3 * faces[3 * t + 1], c = 3 * faces[3 * t + 2];
    const ux = vertices[b] - vertices[a], uy = vertices[b + 1] - vertices[a + 1], uz = vertices[b + 2] - vertices[a + 2];
    const wx = vertices[c] - vertices[a], wy = vertices[c + 1] - vertices[a + 1], wz = vertices[c + 2] - vertices[a + 2];
    fn[3 * t] = uy * wz - uz * wy;
    fn[3 * t + 1] = uz * wx - ux * wz;
    fn[3 * t + 2] = ux * wy - uy * wx;
  }
  const acc = new Float64Array(nv * 3);
  for (let k = 0; k < 3; k++) {
    for (let t = 0; t < nf; t++) {
      const i = 3 * faces[3 * t + k];
      acc[i] += fn[3 * t];
      acc[i + 1] += fn[3 * t + 1];
      acc[i + 2] += fn[3 * t + 2];
    }
  }
  const out = new Float32Array(nv * 3);
  for (let i = 0; i < nv * 3; i += 3) {
    const l = Math.sqrt(acc[i] * acc[i] + acc[i + 1] * acc[i + 1] + acc[i + 2] * acc[i + 2]); // as np.linalg.norm
    if (l > 0) { out[i] = acc[i] / l; out[i + 1] = acc[i + 1] / l; out[i + 2] = acc[i + 2] / l; } else out[i + 2] = 1;
  }
  return out;
}

const pad4 = (n) => (4 - (n % 4)) % 4;

/** glTF 2.0 binary: one mesh/node per part, uint32 indices, float32 positions (mm) and normals. */
export function toGLB(mesh) {
  const vn = vertexNormals(mesh.vertices, mesh.faces);
  const chunks = [];
  let offset = 0;
  const bufferViews = [], accessors = [], meshes = [], nodes = [], materials = [];
  const addView = (bytes, target) => {
    bufferViews.push({ buffer: 0, byteOffset: offset, byteLength: bytes.byteLength, target });
    chunks.push(bytes, new Uint8Array(pad4(bytes.byteLength)));
    offset += bytes.byteLength + pad4(bytes.byteLength);
    return bufferViews.length - 1;
  };
  const nvAll = mesh.vertices.length / 3;
  for (const [name, sel] of partGroups(mesh)) {
    // the part's vertices in ascending index order (np.unique), remapped to 0..n-1
    const used = new Uint8Array(nvAll);
    for (const t of sel) for (let k = 0; k < 3; k++) used[mesh.faces[3 * t + k]] = 1;
    const remap = new Uint32Array(nvAll);
    let n = 0;
    for (let i = 0; i < nvAll; i++) if (used[i]) remap[i] = n++;
    const pos = new Float32Array(n * 3), nrm = new Float32Array(n * 3);
    const min = [Infinity, Infinity, Infinity], max = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < nvAll; i++) {
      if (!used[i]) continue;
      const j = remap[i];
      for (let k = 0; k < 3; k++) {
        const x = mesh.vertices[3 * i + k];
        pos[3 * j + k] = x;
        nrm[3 * j + k] = vn[3 * i + k];
        if (x < min[k]) min[k] = x;
        if (x > max[k]) max[k] = x;
      }
    }
    const idx = new Uint32Array(sel.length * 3);
    sel.forEach((t, q) => { for (let k = 0; k < 3; k++) idx[3 * q + k] = remap[mesh.faces[3 * t + k]]; });
    const le = (a) => new Uint8Array(a.buffer, a.byteOffset, a.byteLength); // every browser is little-endian
    const pv = addView(le(pos), 34962), nvw = addView(le(nrm), 34962), iv = addView(le(idx), 34963);
    accessors.push({ bufferView: pv, componentType: 5126, count: n, type: 'VEC3', min, max });
    accessors.push({ bufferView: nvw, componentType: 5126, count: n, type: 'VEC3' });
    accessors.push({ bufferView: iv, componentType: 5125, count: idx.length, type: 'SCALAR' });
    const colour = PART_COLOURS[name] || DEFAULT_COLOUR;
    materials.push({ name, pbrMetallicRoughness: { baseColorFactor: [...colour, 1.0], metallicFactor: 0.0, roughnessFactor: 0.8 } });
    const a = accessors.length;
    meshes.push({ name, primitives: [{ attributes: { POSITION: a - 3, NORMAL: a - 2 }, indices: a - 1, mode: 4, material: materials.length - 1 }] });
    nodes.push({ name, mesh: meshes.length - 1 });
  }
  nodes.push({ name: 'skull (mm, head frame)', scale: [0.001, 0.001, 0.001], children: nodes.map((_, i) => i) });
  const gltf = {
    asset: { version: '2.0', generator: 'cranio-web' }, scene: 0, scenes: [{ nodes: [nodes.length - 1] }], nodes, meshes,
    materials, accessors, bufferViews, buffers: [{ byteLength: offset }],
  };
  let js = new TextEncoder().encode(JSON.stringify(gltf));
  const jsPadded = new Uint8Array(js.length + pad4(js.length)).fill(0x20);
  jsPadded.set(js);
  js = jsPadded;
  const total = 12 + 8 + js.length + 8 + offset;
  const out = new Uint8Array(total);
  const dv = new DataView(out.buffer);
  dv.setUint32(0, 0x46546C67, true); dv.setUint32(4, 2, true); dv.setUint32(8, total, true);
  dv.setUint32(12, js.length, true); dv.setUint32(16, 0x4E4F534A, true);
  out.set(js, 20);
  let o = 20 + js.length;
  dv.setUint32(o, offset, true); dv.setUint32(o + 4, 0x004E4942, true);
  o += 8;
  for (const c of chunks) { out.set(c, o); o += c.byteLength; }
  return out;
}
