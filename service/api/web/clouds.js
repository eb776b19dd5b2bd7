// Read a cloud file in the browser, only to show its points at once while the API encodes it.
//
// The same formats as service/formats.py (PLY ascii/binary, XYZ/PTS text, NPY); the API stays the
// judge of what is valid: when this preview cannot read a file it returns null and the upload
// goes ahead, so the API's own error message is the one the user sees.

const PLY_TYPES = {
  char: ["getInt8", 1], int8: ["getInt8", 1], uchar: ["getUint8", 1], uint8: ["getUint8", 1],
  short: ["getInt16", 2], int16: ["getInt16", 2], ushort: ["getUint16", 2], uint16: ["getUint16", 2],
  int: ["getInt32", 4], int32: ["getInt32", 4], uint: ["getUint32", 4], uint32: ["getUint32", 4],
  float: ["getFloat32", 4], float32: ["getFloat32", 4], double: ["getFloat64", 8], float64: ["getFloat64", 8],
};

/** The points of a PLY/XYZ/PTS/NPY file as a flat Float32Array [x0, y0, z0, x1, …], or null. */
export function readCloud(fileName, buffer) {
  const extension = fileName.toLowerCase().split(".").pop();
  try {
    const points = extension === "ply" ? readPly(buffer)
      : extension === "npy" ? readNpy(buffer)
      : extension === "xyz" || extension === "pts" ? readText(buffer)
      : null;
    return points && points.length >= 3 && points.every(Number.isFinite) ? points : null;
  } catch {
    return null;
  }
}

function readPly(buffer) {
  const bytes = new Uint8Array(buffer);
  const head = new TextDecoder("latin1").decode(bytes.subarray(0, Math.min(bytes.length, 65536)));
  const end = head.indexOf("end_header");
  if (!head.startsWith("ply") || end < 0) return null;
  const bodyStart = head.indexOf("\n", end) + 1;
  const elements = [];
  let format = null;
  for (const line of head.slice(0, end).split(/\r?\n/)) {
    const words = line.trim().split(/\s+/);
    if (words[0] === "format") format = words[1];
    else if (words[0] === "element") elements.push({ name: words[1], count: Number(words[2]), properties: [] });
    else if (words[0] === "property" && elements.length) {
      const property = words[1] === "list" ? { list: true, name: words[4] } : { type: words[1], name: words[2] };
      elements[elements.length - 1].properties.push(property);
    }
  }
  const vertexIndex = elements.findIndex((element) => element.name === "vertex");
  if (vertexIndex < 0) return null;
  const vertex = elements[vertexIndex];
  const columns = ["x", "y", "z"].map((axis) => vertex.properties.findIndex((p) => p.name === axis));
  if (columns.includes(-1)) return null;
  if (format === "ascii") {
    const text = new TextDecoder().decode(bytes.subarray(bodyStart));
    const lines = text.split(/\r?\n/).filter((line) => line.trim());
    const skip = elements.slice(0, vertexIndex).reduce((sum, element) => sum + element.count, 0);
    const points = new Float32Array(vertex.count * 3);
    for (let i = 0; i < vertex.count; i++) {
      const values = lines[skip + i].trim().split(/\s+/);
      for (let axis = 0; axis < 3; axis++) points[3 * i + axis] = Number(values[columns[axis]]);
    }
    return points;
  }
  const littleEndian = format === "binary_little_endian";
  if (!littleEndian && format !== "binary_big_endian") return null;
  const layout = (element) => {  // byte offset of each property and the row size; null with lists
    let size = 0;
    const offsets = [];
    for (const property of element.properties) {
      if (property.list || !PLY_TYPES[property.type]) return null;
      offsets.push(size);
      size += PLY_TYPES[property.type][1];
    }
    return { offsets, size };
  };
  let offset = bodyStart;
  for (const element of elements.slice(0, vertexIndex)) {
    const rows = layout(element);
    if (!rows) return null;
    offset += rows.size * element.count;
  }
  const rows = layout(vertex);
  if (!rows || offset + rows.size * vertex.count > bytes.length) return null;
  const view = new DataView(buffer);
  const points = new Float32Array(vertex.count * 3);
  const readers = columns.map((column) => [PLY_TYPES[vertex.properties[column].type][0], rows.offsets[column]]);
  for (let i = 0; i < vertex.count; i++) {
    const row = offset + i * rows.size;
    for (let axis = 0; axis < 3; axis++) {
      const [getter, at] = readers[axis];
      points[3 * i + axis] = view[getter](row + at, littleEndian);
    }
  }
  return points;
}

function readText(buffer) {
  let lines = new TextDecoder().decode(buffer).split(/\r?\n/)
    .map((line) => line.replaceAll(",", " ").trim())
    .filter((line) => line && !line.startsWith("#"));
  if (lines.length && lines[0].split(/\s+/).length === 1) lines = lines.slice(1);  // a PTS count line
  const points = new Float32Array(lines.length * 3);
  lines.forEach((line, i) => {
    const values = line.split(/\s+/);
    for (let axis = 0; axis < 3; axis++) points[3 * i + axis] = Number(values[axis]);
  });
  return points;
}

const NPY_TYPES = { "<f4": [Float32Array, 4], "<f8": [Float64Array, 8], "<i4": [Int32Array, 4],
  "<i8": [BigInt64Array, 8], "|u1": [Uint8Array, 1], "|i1": [Int8Array, 1], "<i2": [Int16Array, 2] };

function readNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  if (bytes[0] !== 0x93 || new TextDecoder("latin1").decode(bytes.subarray(1, 6)) !== "NUMPY") return null;
  const view = new DataView(buffer);
  const major = bytes[6];
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const headerStart = major === 1 ? 10 : 12;
  const header = new TextDecoder("latin1").decode(bytes.subarray(headerStart, headerStart + headerLength));
  const descr = /'descr':\s*'([^']+)'/.exec(header);
  const shape = /'shape':\s*\((\d+),\s*(\d+)\s*\)/.exec(header);
  if (!descr || !shape || !NPY_TYPES[descr[1]]) return null;
  const fortran = /'fortran_order':\s*True/.test(header);
  const [count, width] = [Number(shape[1]), Number(shape[2])];
  const [ArrayType, itemSize] = NPY_TYPES[descr[1]];
  const dataStart = headerStart + headerLength;
  const values = new ArrayType(buffer.slice(dataStart, dataStart + count * width * itemSize));
  const points = new Float32Array(count * 3);
  for (let i = 0; i < count; i++) {
    for (let axis = 0; axis < 3; axis++) {
      points[3 * i + axis] = Number(values[fortran ? axis * count + i : i * width + axis]);
    }
  }
  return points;
}

/** {min: [x, y, z], max: [x, y, z]} of a flat point array. */
export function boundsOf(points) {
  const min = [Infinity, Infinity, Infinity];
  const max = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < points.length; i += 3) {
    for (let axis = 0; axis < 3; axis++) {
      min[axis] = Math.min(min[axis], points[i + axis]);
      max[axis] = Math.max(max[axis], points[i + axis]);
    }
  }
  return { min, max };
}
