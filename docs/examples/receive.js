// Receive facerig's frames and meshes from Node.js with the zeromq package (npm install zeromq@6).
//   node receive.js [tcp://127.0.0.1:5556] [frames]
// Reports the frames it missed from the gaps in the header's seq: the server cannot see them.
const zmq = require("zeromq");
// A typed view needs an aligned offset: copy the part's bytes (little-endian, as x86 and ARM are).
const typed = (Type, b) => new Type(b.buffer.slice(b.byteOffset, b.byteOffset + b.length));

async function main(endpoint = "tcp://127.0.0.1:5556", wanted = 100) {
  const sock = new zmq.Subscriber({ receiveHighWaterMark: 2 }); // never ZMQ_CONFLATE on this stream
  sock.connect(endpoint);
  sock.subscribe("frame", "mesh", "topology");
  let triangles = null, vertices = null, frames = 0, missed = 0, lastSeq = null;
  for await (const [topic, header, ...payload] of sock) {
    const h = JSON.parse(header.toString("utf8"));
    const t = topic.toString();
    if (t === "topology") {
      triangles = typed(Int32Array, payload[0]); // triangle_count x 3; payload[1]: UVs, vertex_count x 2
    } else if (t === "mesh") {
      vertices = typed(Float32Array, payload[0]); // vertex_count x 3
    } else if (t === "frame") {
      const pixels = payload[0]; // Buffer of height * width * 3 bytes (rgb8), top row first
      if (lastSeq !== null && h.seq > lastSeq + 1) missed += h.seq - lastSeq - 1;
      lastSeq = h.seq;
      frames += 1;
      console.log(`frame ${h.seq} ${h.width}x${h.height} ${h.format} ${pixels.length} bytes ` +
                  `latents ${JSON.stringify(h.latents)} missed ${missed}` +
                  (vertices && triangles ? ` mesh ${vertices.length / 3} vertices ${triangles.length / 3} triangles` : ""));
      if (frames >= wanted) break;
    }
  }
  sock.close();
}

main(process.argv[2], Number(process.argv[3] || 100));
