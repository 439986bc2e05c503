// Python's float(str) / int(str) for one token, so text the Python runtime accepts (OBJ/PLY/STL numbers,
// --scan-units) is accepted here with the same value: decimal and exponent forms, inf/infinity/nan in any
// case, underscores between digits, surrounding whitespace; no hex floats, no "nan(...)" (strtod takes both,
// Python does not). Values are strtod's (correctly rounded, as Python's).
#pragma once

#include <cctype>
#include <cerrno>
#include <cstdint>
#include <cstdlib>
#include <string>

namespace cranio {
namespace pyfloat {

namespace detail {
inline bool IsSpace(char c) { return c == ' ' || c == '\t' || c == '\n' || c == '\r' || c == '\v' || c == '\f'; }

// Trim, check the underscore rule (only between two digits) and drop underscores.
inline bool Clean(const std::string& in, std::string* out) {
  std::size_t b = 0, e = in.size();
  while (b < e && IsSpace(in[b])) ++b;
  while (e > b && IsSpace(in[e - 1])) --e;
  out->clear();
  for (std::size_t i = b; i < e; ++i) {
    const char c = in[i];
    if (c == '_') {
      if (i == b || i + 1 >= e || !std::isdigit(static_cast<unsigned char>(in[i - 1])) ||
          !std::isdigit(static_cast<unsigned char>(in[i + 1])))
        return false;
      continue;
    }
    out->push_back(c);
  }
  return !out->empty();
}

inline std::string Lower(std::string s) {
  for (char& c : s) c = char(std::tolower(static_cast<unsigned char>(c)));
  return s;
}
}  // namespace detail

// float(s); false where Python raises ValueError.
inline bool ParseFloat(const std::string& s, double* out) {
  std::string t;
  if (!detail::Clean(s, &t)) return false;
  std::string body = t, low;
  bool neg = false;
  if (body[0] == '+' || body[0] == '-') {
    neg = body[0] == '-';
    body = body.substr(1);
  }
  low = detail::Lower(body);
  if (low == "inf" || low == "infinity") {
    *out = neg ? -HUGE_VAL : HUGE_VAL;
    return true;
  }
  if (low == "nan") {
    *out = neg ? -std::nan("") : std::nan("");
    return true;
  }
  // digits [. digits] [e [sign] digits], at least one digit in the mantissa
  std::size_t i = 0, digits = 0;
  while (i < body.size() && std::isdigit(static_cast<unsigned char>(body[i]))) ++i, ++digits;
  if (i < body.size() && body[i] == '.') {
    ++i;
    while (i < body.size() && std::isdigit(static_cast<unsigned char>(body[i]))) ++i, ++digits;
  }
  if (digits == 0) return false;
  if (i < body.size() && (body[i] == 'e' || body[i] == 'E')) {
    ++i;
    if (i < body.size() && (body[i] == '+' || body[i] == '-')) ++i;
    std::size_t ed = 0;
    while (i < body.size() && std::isdigit(static_cast<unsigned char>(body[i]))) ++i, ++ed;
    if (ed == 0) return false;
  }
  if (i != body.size()) return false;
  errno = 0;
  *out = std::strtod(t.c_str(), nullptr);  // overflow gives +-inf as Python's float() does
  return true;
}

// int(s) for a value that fits int64; false where Python raises ValueError or the value does not fit.
inline bool ParseInt(const std::string& s, int64_t* out) {
  std::string t;
  if (!detail::Clean(s, &t)) return false;
  std::size_t i = (t[0] == '+' || t[0] == '-') ? 1 : 0;
  if (i == t.size()) return false;
  for (std::size_t j = i; j < t.size(); ++j)
    if (!std::isdigit(static_cast<unsigned char>(t[j]))) return false;
  errno = 0;
  char* end = nullptr;
  const long long v = std::strtoll(t.c_str(), &end, 10);
  if (errno == ERANGE) return false;
  *out = int64_t(v);
  return true;
}

}  // namespace pyfloat
}  // namespace cranio
