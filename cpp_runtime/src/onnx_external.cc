// A small walk over ONNX ModelProto bytes (protobuf wire format) looking for tensors kept in external
// data, which ONNX Runtime would read from a path outside the bundle and its checksums (issue #14).
// Only the messages that can hold a TensorProto are entered; everything else is skipped by wire type.
// Field numbers from onnx/onnx.proto (IR version 10).
#include <cstdint>
#include <string>

#include "bundle.h"

namespace cranio {
namespace {

enum class Msg { kModel, kGraph, kNode, kAttribute, kFunction, kTrainingInfo, kSparseTensor, kTensor };

struct Reader {
  const uint8_t* p;
  const uint8_t* end;
  bool ok = true;

  bool Varint(uint64_t* v) {
    *v = 0;
    for (int shift = 0; shift < 64; shift += 7) {
      if (p >= end) return ok = false;
      const uint8_t b = *p++;
      *v |= uint64_t(b & 0x7f) << shift;
      if (!(b & 0x80)) return true;
    }
    return ok = false;
  }
  bool Bytes(uint64_t n, const uint8_t** out) {
    if (n > uint64_t(end - p)) return ok = false;
    *out = p;
    p += n;
    return true;
  }
  // Skips one field's value of `wire` type (groups: up to their matching end-group tag).
  bool Skip(uint32_t wire, uint64_t field, int depth) {
    uint64_t v;
    const uint8_t* d;
    switch (wire) {
      case 0: return Varint(&v);
      case 1: return Bytes(8, &d);
      case 5: return Bytes(4, &d);
      case 2: return Varint(&v) && Bytes(v, &d);
      case 3:
        if (depth > kMaxJsonDepth) return ok = false;
        while (Varint(&v)) {
          if ((v & 7) == 4) return (v >> 3) == field || (ok = false);
          if (!Skip(uint32_t(v & 7), v >> 3, depth + 1)) return false;
        }
        return false;
      default: return ok = false;
    }
  }
};

// Which fields of each message hold a sub-message worth entering, and what it is.
bool Child(Msg m, uint64_t field, Msg* child) {
  switch (m) {
    case Msg::kModel:
      if (field == 7) return *child = Msg::kGraph, true;
      if (field == 25) return *child = Msg::kFunction, true;
      if (field == 20) return *child = Msg::kTrainingInfo, true;
      return false;
    case Msg::kTrainingInfo:
      if (field == 1 || field == 2) return *child = Msg::kGraph, true;
      return false;
    case Msg::kGraph:
      if (field == 1) return *child = Msg::kNode, true;
      if (field == 5) return *child = Msg::kTensor, true;
      if (field == 15) return *child = Msg::kSparseTensor, true;
      return false;
    case Msg::kNode:
      if (field == 5) return *child = Msg::kAttribute, true;
      return false;
    case Msg::kFunction:
      if (field == 3) return *child = Msg::kNode, true;
      if (field == 11) return *child = Msg::kAttribute, true;
      return false;
    case Msg::kAttribute:
      if (field == 5 || field == 10) return *child = Msg::kTensor, true;
      if (field == 6 || field == 11) return *child = Msg::kGraph, true;
      if (field == 22 || field == 23) return *child = Msg::kSparseTensor, true;
      return false;
    case Msg::kSparseTensor:
      if (field == 1 || field == 2) return *child = Msg::kTensor, true;
      return false;
    case Msg::kTensor: return false;
  }
  return false;
}

// The external-data location of a StringStringEntryProto list entry with key "location" ("" if not).
std::string EntryLocation(const uint8_t* p, std::size_t n) {
  Reader r{p, p + n};
  std::string key, value;
  uint64_t tag, len;
  const uint8_t* d;
  while (r.p < r.end && r.Varint(&tag)) {
    if ((tag & 7) == 2 && ((tag >> 3) == 1 || (tag >> 3) == 2)) {
      if (!r.Varint(&len) || !r.Bytes(len, &d)) break;
      ((tag >> 3) == 1 ? key : value).assign(reinterpret_cast<const char*>(d), std::size_t(len));
    } else if (!r.Skip(uint32_t(tag & 7), tag >> 3, 0)) {
      break;
    }
  }
  return key == "location" ? value : "";
}

std::string Walk(const uint8_t* p, std::size_t n, Msg m, int depth) {
  if (depth > kMaxJsonDepth) return "has subgraphs nested more than " + std::to_string(kMaxJsonDepth) + " deep";
  Reader r{p, p + n};
  std::string tensor_name, location;
  bool external = false;
  uint64_t tag, len;
  const uint8_t* d;
  while (r.p < r.end && r.Varint(&tag)) {
    const uint32_t wire = uint32_t(tag & 7);
    const uint64_t field = tag >> 3;
    Msg child;
    if (m == Msg::kTensor && field == 14 && wire == 0) {  // data_location: 1 = EXTERNAL
      uint64_t v;
      if (!r.Varint(&v)) break;
      external = external || v == 1;
    } else if (m == Msg::kTensor && (field == 8 || field == 13) && wire == 2) {  // name, external_data
      if (!r.Varint(&len) || !r.Bytes(len, &d)) break;
      if (field == 8) {
        tensor_name.assign(reinterpret_cast<const char*>(d), std::size_t(len));
      } else {
        external = true;
        const std::string loc = EntryLocation(d, std::size_t(len));
        if (!loc.empty()) location = loc;
      }
    } else if (wire == 2 && Child(m, field, &child)) {
      if (!r.Varint(&len) || !r.Bytes(len, &d)) break;
      const std::string found = Walk(d, std::size_t(len), child, depth + 1);
      if (!found.empty()) return found;
    } else if (!r.Skip(wire, field, depth)) {
      break;
    }
  }
  // Malformed bytes end the walk quietly: ONNX Runtime rejects them with its own message.
  if (external)
    return "keeps tensor '" + tensor_name + "' in ONNX external data" +
           (location.empty() ? std::string() : " ('" + location + "')") +
           ", outside the bundle's checksums: bundle models must hold all their weights in the .onnx file";
  return "";
}

}  // namespace

std::string OnnxExternalData(const uint8_t* data, std::size_t size) { return Walk(data, size, Msg::kModel, 0); }

}  // namespace cranio
