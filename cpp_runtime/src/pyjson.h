// JSON text exactly as Python's json.dumps writes it (float repr, ", "/": " separators, indent=N with
// "," item separators, ensure_ascii=False escaping), so the C++ CLI's files equal the Python CLI's byte
// for byte. Header-only so cranio-cli can use it over the shared library.
#pragma once

#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <stdexcept>
#include <string>

#include <nlohmann/json.hpp>

namespace cranio {
namespace pyjson {

using Json = nlohmann::ordered_json;

// repr(float): shortest round-trip digits; exponent form when the decimal exponent is < -4 or >= 16
// ("1e-05", "1.5e+16"), otherwise fixed with at least one fractional digit ("3.0").
inline std::string FloatRepr(double v) {
  if (std::isnan(v) || std::isinf(v)) throw std::invalid_argument("Out of range float values are not JSON compliant");
  if (v == 0) return std::signbit(v) ? "-0.0" : "0.0";
  char buf[64];
  auto res = std::to_chars(buf, buf + sizeof buf, v, std::chars_format::scientific);
  std::string s(buf, res.ptr);
  std::string sign;
  if (s[0] == '-') { sign = "-"; s.erase(0, 1); }
  std::size_t e = s.find('e');
  int exp10 = std::atoi(s.c_str() + e + 1);
  std::string digits;
  for (std::size_t i = 0; i < e; ++i)
    if (s[i] != '.') digits += s[i];
  const int decpt = exp10 + 1;  // digits d1 d2 ... with the point after decpt digits
  std::string out;
  if (decpt <= -4 || decpt > 16) {
    out = digits.substr(0, 1);
    if (digits.size() > 1) out += "." + digits.substr(1);
    char eb[16];
    std::snprintf(eb, sizeof eb, "e%c%02d", exp10 < 0 ? '-' : '+', std::abs(exp10));
    out += eb;
  } else if (decpt <= 0) {
    out = "0." + std::string(std::size_t(-decpt), '0') + digits;
  } else if (std::size_t(decpt) >= digits.size()) {
    out = digits + std::string(std::size_t(decpt) - digits.size(), '0') + ".0";
  } else {
    out = digits.substr(0, std::size_t(decpt)) + "." + digits.substr(std::size_t(decpt));
  }
  return sign + out;
}

// Length of the valid UTF-8 sequence starting at s[i] (Python's strict decoder: no overlongs, no
// surrogates, at most U+10FFFF), or 0 if the byte there does not start one.
inline std::size_t Utf8Length(const std::string& s, std::size_t i) {
  const auto b = [&](std::size_t k) { return static_cast<unsigned char>(s[k]); };
  const unsigned char c = b(i);
  std::size_t n = c >= 0xF0 ? 4 : c >= 0xE0 ? 3 : 2;
  if (c < 0xC2 || c > 0xF4 || i + n > s.size()) return 0;
  for (std::size_t k = 1; k < n; ++k)
    if ((b(i + k) & 0xC0) != 0x80) return 0;
  if ((c == 0xE0 && b(i + 1) < 0xA0) || (c == 0xED && b(i + 1) > 0x9F) || (c == 0xF0 && b(i + 1) < 0x90) ||
      (c == 0xF4 && b(i + 1) > 0x8F))
    return 0;
  return n;
}

// Bytes that are not UTF-8 (a file name like caf\xe9.png) are written as \udcXX, the escapes of Python's
// surrogateescape (os.fsdecode), so the document stays valid UTF-8 and json.loads gives back the name.
inline void String(std::string& o, const std::string& s) {
  o += '"';
  for (std::size_t i = 0; i < s.size(); ++i) {
    const unsigned char c = static_cast<unsigned char>(s[i]);
    if (c >= 0x80) {
      const std::size_t n = Utf8Length(s, i);
      if (n == 0) {
        char b[8];
        std::snprintf(b, sizeof b, "\\udc%02x", c);
        o += b;
      } else {
        o.append(s, i, n);
        i += n - 1;
      }
      continue;
    }
    switch (c) {
      case '"': o += "\\\""; break;
      case '\\': o += "\\\\"; break;
      case '\n': o += "\\n"; break;
      case '\r': o += "\\r"; break;
      case '\t': o += "\\t"; break;
      case '\b': o += "\\b"; break;
      case '\f': o += "\\f"; break;
      default:
        if (c < 0x20) {
          char b[8];
          std::snprintf(b, sizeof b, "\\u%04x", c);
          o += b;
        } else {
          o += char(c);
        }
    }
  }
  o += '"';
}

inline void Dump(std::string& o, const Json& j, int indent, int level, bool compact = false) {
  auto newline = [&](int lvl) {
    o += '\n';
    o.append(std::size_t(indent) * std::size_t(lvl), ' ');
  };
  switch (j.type()) {
    case Json::value_t::null: o += "null"; return;
    case Json::value_t::boolean: o += j.get<bool>() ? "true" : "false"; return;
    case Json::value_t::number_integer: o += std::to_string(j.get<int64_t>()); return;
    case Json::value_t::number_unsigned: o += std::to_string(j.get<uint64_t>()); return;
    case Json::value_t::number_float: o += FloatRepr(j.get<double>()); return;
    case Json::value_t::string: String(o, j.get_ref<const std::string&>()); return;
    case Json::value_t::array: {
      if (j.empty()) { o += "[]"; return; }
      o += '[';
      bool first = true;
      for (const auto& v : j) {
        if (!first) o += indent >= 0 || compact ? "," : ", ";
        if (indent >= 0) newline(level + 1);
        Dump(o, v, indent, level + 1, compact);
        first = false;
      }
      if (indent >= 0) newline(level);
      o += ']';
      return;
    }
    case Json::value_t::object: {
      if (j.empty()) { o += "{}"; return; }
      o += '{';
      bool first = true;
      for (auto it = j.begin(); it != j.end(); ++it) {
        if (!first) o += indent >= 0 || compact ? "," : ", ";
        if (indent >= 0) newline(level + 1);
        String(o, it.key());
        o += compact ? ":" : ": ";
        Dump(o, it.value(), indent, level + 1, compact);
        first = false;
      }
      if (indent >= 0) newline(level);
      o += '}';
      return;
    }
    default: throw std::invalid_argument("value is not JSON serializable");
  }
}

// json.dumps(value, indent=indent) with indent < 0 meaning None; compact = separators=(",", ":").
inline std::string Dumps(const Json& j, int indent = -1, bool compact = false) {
  std::string o;
  Dump(o, j, indent, 0, compact);
  return o;
}

}  // namespace pyjson
}  // namespace cranio
