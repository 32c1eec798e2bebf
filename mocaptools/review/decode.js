// Decoding of the review page's embedded binaries, started while the page is still being parsed.
// The glb and the markers are base64-encoded and cut in script elements (one class each); a classic script
// after each calls reviewDecode(name). window.reviewDecoding[name] is a promise of the ArrayBuffer.
function base64Bytes(text) {
  if (Uint8Array.fromBase64) return Uint8Array.fromBase64(text);
  const bin = atob(text), out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}
window.reviewDecoding = {};
function reviewDecode(name) {
  const parts = Array.from(document.getElementsByClassName(name), (e) => base64Bytes(e.textContent));
  const out = new Uint8Array(parts.reduce((n, p) => n + p.length, 0));
  let at = 0;
  for (const p of parts) { out.set(p, at); at += p.length; }
  window.reviewDecoding[name] = Promise.resolve(out.buffer);
}
