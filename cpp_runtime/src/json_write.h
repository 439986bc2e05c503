// JSON documents written with nlohmann-json (ordered_json keeps the schema's key order). The parity
// contract is the VALUES (docs/contract.md "JSON documents"): float32 numbers are widened to double,
// which nlohmann prints shortest-round-trip, so they parse back to the same float32 bit for bit. Header-only
// so the library (person JSON of the C ABI) and the CLI's tools library use the same few rules.
#pragma once

#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <string>

#include <nlohmann/json.hpp>

namespace cranio {
namespace json_write {

using Json = nlohmann::ordered_json;

// A non-finite number is a bug upstream: refuse it (nlohmann would write null, Python's allow_nan=False raises).
struct NonFinite : std::domain_error {
  using std::domain_error::domain_error;
};

inline double Finite(double v, const char* key) {
  if (!std::isfinite(v)) throw NonFinite(std::string(key) + " is " + (std::isnan(v) ? "NaN" : "infinite"));
  return v;
}

inline Json Floats(const float* p, std::size_t n, const char* key) {
  Json a = Json::array();
  for (std::size_t i = 0; i < n; ++i) a.push_back(Finite(double(p[i]), key));
  return a;
}

inline Json Rows(const float* p, std::size_t rows, std::size_t cols, const char* key) {
  Json a = Json::array();
  for (std::size_t r = 0; r < rows; ++r) a.push_back(Floats(p + r * cols, cols, key));
  return a;
}

// indent < 0: one line. Bytes that are not UTF-8 (a file name like caf\xe9.png) become U+FFFD, as the
// Python runtime's fsio.display does, so the document stays valid UTF-8.
inline std::string Dump(const Json& j, int indent = -1) {
  return j.dump(indent, ' ', false, Json::error_handler_t::replace);
}

}  // namespace json_write
}  // namespace cranio
