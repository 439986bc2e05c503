// cranio-cli: predict | info | bench, with the flags, output files, JSON and exit codes of the Python
// CLI (sdk/cranio/cli.py). Exit codes of predict: 0 every input gave a face; 3 some input had no face;
// 4 some input could not be read (precedence over 3); 5 some output could not be written (precedence over 4);
// 2 usage or configuration error. info/bench: 0 or 2.
// --overlay writes OUTDIR/<name>.overlay.png for image inputs (tools/overlay.cc, OpenCV, CLI-side only);
// --render front|side|both writes each face's skull alone, <name>[.face<i>].skull_front.png / .skull_side.png.
// Face scans (.obj/.ply/.stl, read by tools/mesh_read.cc) go through Predictor::PredictScan, with
// --scan-units as the Python CLI's; their JSON has input_type "scan" and the skull in the scan's frame.
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/utsname.h>
#include <fcntl.h>
#include <unistd.h>
#include <dirent.h>
#include <limits.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <map>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "cranio/cranio.h"
#include "image_io.h"
#include "input_file.h"
#include "mesh_read.h"
#include "overlay.h"
#include "result_json.h"

#ifndef CRANIO_DEFAULT_BUNDLE
#define CRANIO_DEFAULT_BUNDLE ""
#endif
#ifndef CRANIO_SAMPLE_IMAGE
#define CRANIO_SAMPLE_IMAGE ""
#endif

namespace {

using Json = nlohmann::ordered_json;  // keeps the Python CLI's key order

// JSON text as nlohmann writes it (indent < 0: one line); bytes that are not UTF-8 become U+FFFD.
std::string Dump(const Json& j, int indent = -1) { return j.dump(indent, ' ', false, Json::error_handler_t::replace); }

// A JSON array or number for human text: "[1, 3, 128, 128]", "0.5".
std::string Text(const Json& j) {
  if (!j.is_array()) return Dump(j);
  std::string s = "[";
  for (const auto& v : j) s += (s.size() > 1 ? ", " : "") + Text(v);
  return s + "]";
}
constexpr int kExitOk = 0, kExitUsage = 2, kExitNoFace = 3, kExitUnreadable = 4, kExitOutput = 5;
const std::set<std::string> kImageExts = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff",
                                          ".jp2", ".pgm", ".ppm", ".pbm", ".pnm"};
const std::set<std::string> kScanExts = {".obj", ".ply", ".stl"};

struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// A problem writing an output (not a problem with the input): exit code kExitOutput.
struct OutputError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

const char* kUsage =
    "usage: cranio-cli [--version] {predict,info,bench} ...\n"
    "  predict IMAGE_OR_DIR... -o OUTDIR [--format {obj,ply,stl,glb}] [--parts] [--all-faces | --max-faces N]\n"
    "          [--overlay] [--overlay-mode {fill,wireframe,uncertainty}] [--render {front,side,both}] [--bundle PATH]\n"
    "          [--threads N] [--full-range] [--no-fallback] [--no-recrop] [--refine-landmarks] [--sex {unknown,female,male}]\n"
    "          [--score-threshold S] [--presence-threshold P] [--session-cache DIR | --no-session-cache]\n"
    "          [--scan-units U] [--json] [-q] [--same-person [--joint]] [--landmarks-only | --no-skull]\n"
    "          --session-cache DIR: keep ONNX Runtime's optimised graphs in DIR (this machine's cache; faster start);\n"
    "          default $CRANIO_SESSION_CACHE (\"\" = off), else $XDG_CACHE_HOME/cranio/sessions or ~/.cache/cranio/sessions\n"
    "          --landmarks-only: detector and landmarks only (no face fit, no skull, no mesh; photos only);\n"
    "          --no-skull: landmarks and face fit, no skull (no mesh; photos only)\n"
    "          --same-person: the photos show ONE person: one skull OUTDIR/person.skull.<ext> + OUTDIR/person.json\n"
    "          --joint: with --same-person, fit one face shape to all kept views' landmarks in perspective instead of\n"
    "          averaging the views' shapes; kept only when plausible, else the average (person.json's combination)\n"
    "          --overlay: OUTDIR/<name>.overlay.png, the skull over the photo; --render: the skull alone (512x512\n"
    "          PNG, photos and scans), OUTDIR/<name>.skull_front.png (facing it) and/or .skull_side.png (its left)\n"
    "  info    [--bundle PATH] [--json]\n"
    "  bench   [--image PATH] [--runs N] [--warmup N] [--full-range] [--bundle PATH] [--threads N]\n"
    "          [--session-cache DIR] [--json]\n"
    "The bundle defaults to $CRANIO_BUNDLE, else the one this build was configured with.\n";

// --- small path helpers (Python pathlib semantics where outputs depend on them) ----------------------
std::string Lower(std::string s) {
  for (char& c : s) c = char(std::tolower(static_cast<unsigned char>(c)));
  return s;
}

// str(Path(s)): collapse '//' and '.' components, drop a trailing '/'.
std::string PyPath(const std::string& s) {
  if (s.empty()) return ".";
  std::vector<std::string> parts;
  std::stringstream ss(s);
  std::string part;
  while (std::getline(ss, part, '/'))
    if (!part.empty() && part != ".") parts.push_back(part);
  std::string out = s[0] == '/' ? "/" : "";
  for (std::size_t i = 0; i < parts.size(); ++i) out += (i ? "/" : "") + parts[i];
  return out.empty() ? "." : out;
}

std::string Join(const std::string& dir, const std::string& name) {
  std::string d = PyPath(dir);
  if (d == ".") return name;
  return d == "/" ? "/" + name : d + "/" + name;
}

std::string BaseName(const std::string& p) {
  std::size_t s = p.find_last_of('/');
  return s == std::string::npos ? p : p.substr(s + 1);
}

std::string Suffix(const std::string& name) {  // Path.suffix (Python 3.11)
  std::size_t i = name.rfind('.');
  return (i != std::string::npos && i > 0 && i < name.size() - 1) ? name.substr(i) : "";
}

std::string Stem(const std::string& name) { return name.substr(0, name.size() - Suffix(name).size()); }

// Path.resolve() (non-strict): the real path of the longest existing prefix plus the rest.
std::string Resolve(const std::string& p) {
  std::string abs = p;
  if (abs.empty() || abs[0] != '/') {
    char cwd[PATH_MAX];
    if (getcwd(cwd, sizeof cwd)) abs = std::string(cwd) + "/" + p;
  }
  abs = PyPath(abs);
  std::string head = abs, tail;
  char buf[PATH_MAX];
  while (true) {
    if (realpath(head.c_str(), buf)) {
      std::string r = buf;
      return tail.empty() ? r : (r == "/" ? "/" + tail : r + "/" + tail);
    }
    std::size_t s = head.find_last_of('/');
    if (s == std::string::npos || head == "/") return abs;
    std::string last = head.substr(s + 1);
    tail = tail.empty() ? last : last + "/" + tail;
    head = s == 0 ? "/" : head.substr(0, s);
  }
}

bool IsDir(const std::string& p) {
  struct stat st;
  return stat(p.c_str(), &st) == 0 && S_ISDIR(st.st_mode);
}
bool IsFile(const std::string& p) {
  struct stat st;
  return stat(p.c_str(), &st) == 0 && S_ISREG(st.st_mode);
}
bool Exists(const std::string& p) {
  struct stat st;
  return stat(p.c_str(), &st) == 0;
}

void MakeDirs(const std::string& p) {
  std::string cur;
  std::stringstream ss(p);
  std::string part;
  if (!p.empty() && p[0] == '/') cur = "/";
  while (std::getline(ss, part, '/')) {
    if (part.empty()) continue;
    cur += (cur.empty() || cur == "/" ? "" : "/") + part;
    if (!IsDir(cur) && mkdir(cur.c_str(), 0777) != 0 && errno != EEXIST)
      throw OutputError("cannot create output directory " + PyPath(p) + " (" + std::strerror(errno) + ")");
  }
}

// Permissions of a new output as fopen would give it (0666 less the umask; mkstemp creates 0600).
mode_t FileMode() {
  static const mode_t mode = [] {
    const mode_t m = umask(0);
    umask(m);
    return mode_t(0666 & ~m);
  }();
  return mode;
}

// Writes `data` to `path` without following or truncating anything already there (issue #14): a fresh
// temporary created exclusively (mkostemps: O_CREAT|O_EXCL, which never follows a symlink) in the
// target's directory, written, fsync'ed, then renamed over `path` (rename replaces a link at `path`
// itself, never its target). On any failure the temporary is removed and `path` is untouched.
void WriteAtomic(const std::string& path, const std::string& data) {
  const std::size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "." : path.substr(0, slash + 1);
  std::string tmpl = dir + "." + BaseName(path) + ".XXXXXX.partial";
  if (BaseName(path).size() > 200) tmpl = dir + ".cranio.XXXXXX.partial";  // stay under NAME_MAX
  std::vector<char> name(tmpl.begin(), tmpl.end());
  name.push_back('\0');
  const int fd = mkostemps(name.data(), 8, O_CLOEXEC);
  if (fd < 0) throw OutputError("cannot write output " + path + " (" + std::strerror(errno) + ")");
  const std::string tmp = name.data();
  int err = 0;
  for (std::size_t off = 0; off < data.size() && !err;) {
    const ssize_t n = write(fd, data.data() + off, data.size() - off);
    if (n < 0 && errno != EINTR) err = errno;
    if (n > 0) off += std::size_t(n);
  }
  if (!err && fchmod(fd, FileMode()) != 0) err = errno;
  if (!err && fsync(fd) != 0) err = errno;
  if (close(fd) != 0 && !err) err = errno;
  if (!err && std::rename(tmp.c_str(), path.c_str()) != 0) err = errno;
  if (err) {
    unlink(tmp.c_str());
    throw OutputError("cannot write output " + path + " (" + std::strerror(err) + ")");
  }
}

std::string DefaultBundle(const std::string& given) {
  if (!given.empty()) return given;
  const char* env = std::getenv("CRANIO_BUNDLE");
  if (env && *env) return env;
  if (*CRANIO_DEFAULT_BUNDLE) return CRANIO_DEFAULT_BUNDLE;
  throw UsageError("no bundle given: pass --bundle PATH or set CRANIO_BUNDLE");
}

// --- argument parsing: CLI11, argparse's behaviour and wording where the Python CLI's tests look ---------
// --opt value and --opt=value, flags, positionals anywhere and after "--", the last of a repeated option
// wins; -h/--help and --version are handled in main. Values are kept as text and checked by ToInt /
// ToFloat / Choice below, which word their errors as argparse does.
struct Args {
  std::vector<std::string> positional;
  std::map<std::string, std::string> values;  // by the option's first name ("-o", "--format")
  std::set<std::string> flags;
};

// `valued` and `flags`: CLI11 names ("-o,--output"); the key is the first name. Parses argv[start..].
Args Parse(int argc, char** argv, int start, const std::vector<std::string>& valued, const std::vector<std::string>& flags,
           bool positionals = false) {
  CLI::App app;
  app.set_help_flag();  // -h/--help: main prints the usage text
  app.option_defaults()->multi_option_policy(CLI::MultiOptionPolicy::TakeLast);
  Args a;
  auto key = [](const std::string& names) { return names.substr(0, names.find(',')); };
  std::vector<std::pair<std::string, CLI::Option*>> opts, fl;
  std::map<CLI::Option*, std::string> shown;  // argparse's "-o/--output"
  for (const auto& n : valued) {
    opts.emplace_back(key(n), app.add_option(n)->type_size(1)->expected(1));
    shown[opts.back().second] = n;
    std::replace(shown[opts.back().second].begin(), shown[opts.back().second].end(), ',', '/');
  }
  for (const auto& n : flags) fl.emplace_back(key(n), app.add_flag(n));
  if (positionals) app.add_option("inputs", a.positional)->multi_option_policy(CLI::MultiOptionPolicy::TakeAll);
  std::vector<std::string> args;  // CLI11 takes them last to first
  for (int i = argc - 1; i >= start; --i) args.emplace_back(argv[i]);
  try {
    app.parse(args);
  } catch (const CLI::ExtrasError&) {
    std::string extra;
    for (const auto& x : app.remaining()) extra += (extra.empty() ? "" : " ") + x;
    throw UsageError("unrecognized arguments: " + extra);
  } catch (const CLI::ArgumentMismatch& e) {  // an option without its value
    const std::string m = e.what();  // "--bundle: 1 required TEXT missing"
    for (const auto& o : opts)
      if (m.rfind(o.second->get_name() + ":", 0) == 0) throw UsageError("argument " + shown[o.second] + ": expected one argument");
    throw UsageError(m);
  } catch (const CLI::ParseError& e) {
    throw UsageError(e.what());
  }
  for (const auto& o : opts)
    if (o.second->count()) a.values[o.first] = o.second->results().back();
  for (const auto& f : fl)
    if (f.second->count()) a.flags.insert(f.first);
  return a;
}

// --session-cache DIR of predict and bench ("" = off, PredictorOptions::session_cache_dir).
std::string SessionCacheDir(const Args& a) {
  const auto it = a.values.find("--session-cache");
  if (it == a.values.end()) return "";
  const std::string& dir = it->second;
  if (dir.empty()) throw UsageError("--session-cache needs a directory");
  return dir;
}

// predict's cache when neither --session-cache nor --no-session-cache is given: cranio.session.default_cache_dir
// (docs/session_cache.md): $CRANIO_SESSION_CACHE ("" = off), else $XDG_CACHE_HOME (absolute) or ~/.cache, plus
// cranio/sessions, created 0700; "" (off, silently) where it cannot be created or written.
std::string DefaultSessionCacheDir() {
  if (const char* env = std::getenv("CRANIO_SESSION_CACHE")) return env;
  std::string base;
  const char* xdg = std::getenv("XDG_CACHE_HOME");
  const char* home = std::getenv("HOME");
  if (xdg && xdg[0] == '/')
    base = xdg;
  else if (home && home[0] == '/')
    base = std::string(home) + "/.cache";
  else
    return "";
  const std::string dir = base + "/cranio/sessions";
  // mkdir -p, the last component 0700 (as Python's Path.mkdir(0o700, parents=True)); EEXIST is fine
  for (size_t i = 1; i <= dir.size(); ++i)
    if ((i == dir.size() || dir[i] == '/') && mkdir(dir.substr(0, i).c_str(), i == dir.size() ? 0700 : 0777) != 0 &&
        errno != EEXIST)
      return "";
  struct stat st;
  if (stat(dir.c_str(), &st) != 0 || !S_ISDIR(st.st_mode) || access(dir.c_str(), W_OK | X_OK) != 0) return "";
  return dir;
}

std::string PredictSessionCacheDir(const Args& a) {
  if (a.flags.count("--no-session-cache")) {
    if (a.values.count("--session-cache")) throw UsageError("--session-cache and --no-session-cache contradict each other");
    return "";
  }
  return a.values.count("--session-cache") ? SessionCacheDir(a) : DefaultSessionCacheDir();
}

int ToInt(const std::string& opt, const std::string& v) {
  char* end = nullptr;
  errno = 0;
  long x = std::strtol(v.c_str(), &end, 10);
  if (v.empty() || *end || errno || x < INT_MIN || x > INT_MAX) throw UsageError("argument " + opt + ": invalid int value: '" + v + "'");
  return int(x);
}

float ToFloat(const std::string& opt, const std::string& v) {
  char* end = nullptr;
  double x = std::strtod(v.c_str(), &end);
  if (v.empty() || *end) throw UsageError("argument " + opt + ": invalid float value: '" + v + "'");
  return float(x);
}

std::string Choice(const std::string& opt, const std::string& v, const std::vector<std::string>& choices) {
  if (std::find(choices.begin(), choices.end(), v) == choices.end()) {
    std::string c;
    for (const auto& x : choices) c += (c.empty() ? "'" : ", '") + x + "'";
    throw UsageError("argument " + opt + ": invalid choice: '" + v + "' (choose from " + c + ")");
  }
  return v;
}

// --- predict ---------------------------------------------------------------------------------------
struct Progress {
  int total;
  bool quiet, tty;
  void Item(int i, const std::string& name, const std::string& msg) const {
    if (quiet) return;
    if (tty) {
      const int width = 24;
      int done = int(width * i / std::max(1, total));
      std::fprintf(stderr, "\r\x1b[K[%s%s] %d/%d %s: %s", std::string(std::size_t(done), '#').c_str(),
                   std::string(std::size_t(width - done), '.').c_str(), i, total, name.c_str(), msg.c_str());
      if (i == total) std::fputc('\n', stderr);
    } else {
      std::fprintf(stderr, "[%d/%d] %s: %s\n", i, total, name.c_str(), msg.c_str());
    }
    std::fflush(stderr);
  }
  void Problem(const std::string& name, const std::string& msg) const {
    if (tty && !quiet) std::fputs("\r\x1b[K", stderr);
    // as the Python CLI: messages that already start with the input's name are not prefixed again
    if (msg.rfind(name, 0) == 0) std::fprintf(stderr, "cranio predict: %s\n", msg.c_str());
    else std::fprintf(stderr, "cranio predict: %s: %s\n", name.c_str(), msg.c_str());
    std::fflush(stderr);
  }
};

// A file name as valid UTF-8 text: bytes that are not UTF-8 become U+FFFD (the Python CLI's fsio.display, and
// what the JSON writer does), so the outputs on disk are the names their result document gives.
std::string Display(const std::string& s) { return Json::parse(Dump(Json(s))).get<std::string>(); }

// Output base names: the stem; the full file name when stems collide; then -2, -3, ... (cli.py _output_names).
std::vector<std::string> OutputNames(const std::vector<std::string>& files) {
  std::vector<std::string> stems, lower, names, out;
  for (const auto& f : files) {
    stems.push_back(Display(Stem(BaseName(f))));
    lower.push_back(Lower(stems.back()));
  }
  // A stem that is another stem plus ".face<digits>" would take that input's per-face names (x.face0.png
  // and x.png's first face): it uses its full file name too.
  auto face_of_other = [&](std::size_t i) {
    const std::size_t f = lower[i].rfind(".face");
    if (f == std::string::npos || f == 0 || f + 5 >= lower[i].size() ||
        lower[i].find_first_not_of("0123456789", f + 5) != std::string::npos)
      return false;
    return std::find(lower.begin(), lower.end(), lower[i].substr(0, f)) != lower.end();
  };
  for (std::size_t i = 0; i < files.size(); ++i)
    names.push_back(std::count(lower.begin(), lower.end(), lower[i]) > 1 || face_of_other(i) ? Display(BaseName(files[i])) : stems[i]);
  std::map<std::string, int> used;
  for (std::string n : names) {
    std::string key = Lower(n);
    if (used.count(key)) {
      used[key] += 1;
      std::string n2 = n + "-" + std::to_string(used[key]);
      while (used.count(Lower(n2))) {
        used[key] += 1;
        n2 = n + "-" + std::to_string(used[key]);
      }
      n = n2;
    }
    used.emplace(Lower(n), 1);
    out.push_back(n);
  }
  return out;
}

int Predict(int argc, char** argv) {
  Args a = Parse(argc, argv, 2,
                 {"-o,--output", "--format", "--overlay-mode", "--render", "--max-faces", "--bundle", "--threads", "--sex",
                  "--score-threshold", "--presence-threshold", "--scan-units", "--session-cache"},
                 {"--parts", "--overlay", "--all-faces", "--full-range", "--no-fallback", "--no-recrop", "--refine-landmarks",
                  "--same-person", "--joint", "--landmarks-only", "--no-skull", "--json", "-q,--quiet", "--no-session-cache"},
                 true);
  if (a.positional.empty()) throw UsageError("the following arguments are required: IMAGE_OR_DIR");
  if (!a.values.count("-o")) throw UsageError("the following arguments are required: -o/--output");
  std::string ext = a.values.count("--format") ? Choice("--format", a.values["--format"], {"obj", "ply", "stl", "glb"}) : "obj";
  const bool overlay = a.flags.count("--overlay") > 0;
  const std::string mode_name =
      a.values.count("--overlay-mode") ? Choice("--overlay-mode", a.values["--overlay-mode"], {"fill", "wireframe", "uncertainty"}) : "fill";
  const cranio_cli::OverlayMode overlay_mode = mode_name == "fill"        ? cranio_cli::OverlayMode::kFill
                                               : mode_name == "wireframe" ? cranio_cli::OverlayMode::kWireframe
                                                                          : cranio_cli::OverlayMode::kUncertainty;
  std::vector<std::string> views;  // --render: the standard views to write per face
  if (a.values.count("--render")) {
    const std::string r = Choice("--render", a.values["--render"], {"front", "side", "both"});
    views = r == "both" ? std::vector<std::string>{"front", "side"} : std::vector<std::string>{r};
  }
  if (a.flags.count("--all-faces") && a.values.count("--max-faces"))
    throw UsageError("argument --max-faces: not allowed with argument --all-faces");
  const bool same_person = a.flags.count("--same-person") > 0;
  const bool joint = a.flags.count("--joint") > 0;
  if (joint && !same_person) throw UsageError("argument --joint: only with --same-person");
  for (const char* other : {"--all-faces", "--max-faces"})
    if (same_person && (a.flags.count(other) || a.values.count(other)))
      throw UsageError(std::string("argument --same-person: not allowed with argument ") + other);
  cranio::PredictorOptions cfg;
  cfg.max_faces = 1;
  if (a.flags.count("--all-faces")) cfg.max_faces = 0;
  if (a.values.count("--max-faces")) {
    cfg.max_faces = ToInt("--max-faces", a.values["--max-faces"]);
    if (cfg.max_faces < 1) throw UsageError("--max-faces must be >= 1, got " + a.values["--max-faces"]);
  }
  cfg.num_threads = a.values.count("--threads") ? ToInt("--threads", a.values["--threads"]) : 1;
  if (cfg.num_threads < 1 || cfg.num_threads > 256) throw UsageError("--threads must be in [1, 256], got " + a.values["--threads"]);
  if (a.values.count("--sex")) {
    const std::string sex = Choice("--sex", a.values["--sex"], {"unknown", "female", "male"});
    cfg.sex = sex == "male" ? cranio::Sex::kMale : sex == "female" ? cranio::Sex::kFemale : cranio::Sex::kUnknown;
  }
  for (const char* opt : {"--score-threshold", "--presence-threshold"})
    if (a.values.count(opt)) {
      float v = ToFloat(opt, a.values[opt]);
      if (!(v >= 0.0f && v <= 1.0f))
        throw UsageError(std::string(opt == std::string("--score-threshold") ? "score_threshold" : "presence_threshold") +
                         " must be a number in [0, 1] or None, got " + a.values[opt]);
      (opt == std::string("--score-threshold") ? cfg.score_threshold : cfg.presence_threshold) = v;
    }
  cfg.full_range = a.flags.count("--full-range") > 0;
  cfg.fallback = a.flags.count("--no-fallback") == 0;
  cfg.recrop = a.flags.count("--no-recrop") == 0;
  cfg.refine_landmarks = a.flags.count("--refine-landmarks") > 0;
  cfg.session_cache_dir = PredictSessionCacheDir(a);
  if (cfg.full_range && !cfg.fallback)  // as cli.py _predict_settings: the fallback is the full-range pass
    throw UsageError("--no-fallback is for the short-range detector; --full-range runs the full-range one alone");
  // mm (default), cm, m, in, auto, or a positive finite number of mm per unit
  const std::string units_arg = a.values.count("--scan-units") ? a.values["--scan-units"] : "mm";
  const cranio::ScanUnits scan_units = cranio::ScanUnits::Parse(units_arg);
  // usage errors, as cli.py _scan_units: an unknown name, or a number that is not positive and finite (nan)
  if (!scan_units.is_number && !std::set<std::string>{"mm", "cm", "m", "in", "auto"}.count(scan_units.name))
    throw UsageError("--scan-units must be one of cm, in, m, mm, auto, or a positive number of mm per scan unit; got '" +
                     units_arg + "'");
  if (scan_units.is_number && !(std::isfinite(scan_units.mm_per_unit) && scan_units.mm_per_unit > 0))
    throw UsageError("--scan-units must be a positive finite number of mm per scan unit, got '" + units_arg + "'");
  const bool json_out = a.flags.count("--json") > 0, quiet = a.flags.count("-q") > 0, parts = a.flags.count("--parts") > 0;
  const std::string outdir = a.values["-o"];
  if (Exists(outdir) && !IsDir(outdir)) throw UsageError("-o " + PyPath(outdir) + ": exists and is not a directory");

  // Expand inputs in the order given (a problem with the second argument is reported second): explicit
  // files whatever their extension, directories' images/scans sorted by name. Directory entries with an
  // image/scan name that cannot be read as a file (dangling or looping symlinks, FIFOs, devices) are
  // reported, not skipped without a word.
  struct Item {
    std::string path, problem;  // problem empty: a file to predict
  };
  std::vector<Item> items;
  std::vector<std::string> files;
  std::set<std::string> seen;  // resolved paths of the inputs: never overwritten
  for (const std::string& arg : a.positional) {
    if (!IsDir(arg)) {
      const std::string problem = cranio_io::InputProblem(arg);
      if (problem.empty() && !seen.insert(Resolve(arg)).second) continue;
      items.push_back({problem.empty() ? PyPath(arg) : arg, problem});
      if (problem.empty()) files.push_back(PyPath(arg));
      continue;
    }
    std::vector<std::string> all;
    DIR* d = opendir(arg.c_str());
    if (!d) {
      items.push_back({arg, std::string("cannot list directory (") + std::strerror(errno) + ")"});
      continue;
    }
    while (dirent* e = readdir(d)) {
      std::string n = e->d_name;
      if (n != "." && n != "..") all.push_back(n);
    }
    closedir(d);
    std::sort(all.begin(), all.end());
    // Our own outputs are not picked up again, so re-running with -o pointing into an input directory does
    // not feed skulls back in as scans (cli.py _own_output): <name>.overlay.png, and <name>...skull.* meshes
    // whose first 512 bytes carry our writers' mark. A user's scan that happens to be named x.skull.obj is
    // an input, and so is never overwritten.
    auto own_output = [&](const std::string& full, const std::string& n) {
      const std::string low = Lower(n);
      for (const std::string own : {".overlay.png", ".skull_front.png", ".skull_side.png"})
        if (low.size() >= own.size() && low.compare(low.size() - own.size(), own.size(), own) == 0) return true;
      if (low.find(".skull.") == std::string::npos) return false;
      std::string head(512, '\0');
      const int fd = open(full.c_str(), O_RDONLY | O_NONBLOCK | O_CLOEXEC);
      if (fd < 0) return false;
      const ssize_t got = read(fd, &head[0], head.size());
      close(fd);
      head.resize(got > 0 ? std::size_t(got) : 0);
      return head.find("cranio skull mesh") != std::string::npos || head.find("\"generator\":\"cranio\"") != std::string::npos;
    };
    std::size_t taken = 0;
    for (const auto& n : all) {
      const std::string sfx = Lower(Suffix(n));
      if (!kImageExts.count(sfx) && !kScanExts.count(sfx)) continue;
      const std::string full = Join(arg, n);
      const std::string problem = cranio_io::InputProblem(full);
      if (problem.rfind("is a directory", 0) == 0) continue;  // a folder named like an image
      ++taken;
      if (!problem.empty()) {
        items.push_back({full, problem});
        continue;
      }
      if (own_output(full, n)) {
        --taken;
        continue;
      }
      if (!seen.insert(Resolve(full)).second) continue;
      items.push_back({full, ""});
      files.push_back(full);
    }
    if (taken == 0) items.push_back({arg, "directory contains no images or scans"});
  }
  const std::vector<std::string> names = OutputNames(files);
  const std::string out_real = Resolve(outdir);
  auto is_input = [&](const std::string& fname) { return seen.count(Resolve(out_real + "/" + fname)) > 0; };
  // the names each input's files take when it has one face (more faces: .face<i> names, checked when written)
  auto fixed_names = [&](std::size_t i) {
    std::vector<std::string> c = {names[i] + ".json", names[i] + ".skull." + ext, names[i] + ".overlay.png"};
    for (const auto& v : views) c.push_back(names[i] + ".skull_" + v + ".png");
    return c;
  };
  for (std::size_t i = 0; i < files.size(); ++i)
    for (const std::string& c : fixed_names(i))
      if (is_input(c)) throw UsageError("refusing to run: output " + out_real + "/" + c + " would overwrite an input file");
  // Every output name of the batch is reserved before anything is written (case-insensitively, for
  // case-insensitive file systems): an input's files may not take a name another input's files have, e.g.
  // x.png's second face (x.face0.skull.obj) and the input x.face0.jpg. The input that would collide gets
  // an error naming both, and writes nothing.
  std::map<std::string, std::size_t> claimed;
  for (std::size_t i = 0; i < files.size(); ++i)
    for (const std::string& c : fixed_names(i)) claimed.emplace(Lower(c), i);

  // Stage options (cli.py --landmarks-only / --no-skull, PredictorOptions::output_face_params / output_skull):
  // no skull to write, draw or combine, so the flags that need one are usage errors, as are scans and videos.
  const bool landmarks_only = a.flags.count("--landmarks-only") > 0, no_skull = a.flags.count("--no-skull") > 0;
  if (landmarks_only && no_skull) throw UsageError("argument --no-skull: not allowed with argument --landmarks-only");
  const std::string stage_flag = landmarks_only ? "--landmarks-only" : no_skull ? "--no-skull" : "";
  if (!stage_flag.empty()) {
    std::string clash;
    for (const auto& o : {std::make_pair("--parts", parts), std::make_pair("--overlay", overlay),
                          std::make_pair("--render", !views.empty()), std::make_pair("--same-person", same_person)})
      if (o.second) clash += (clash.empty() ? "" : ", ") + std::string(o.first);
    if (!clash.empty()) throw UsageError(stage_flag + " writes no skull: not allowed with " + clash);
    static const std::set<std::string> kVideo = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"};
    for (const std::string& f : files) {
      const std::string sfx = Lower(Suffix(BaseName(f)));
      if (kScanExts.count(sfx) || kVideo.count(sfx))
        throw UsageError(stage_flag + " is for photos: " + f + " is a scan or a video");
    }
    cfg.output_face_params = !landmarks_only;
    cfg.output_skull = false;
  }
  cfg.bundle_path = DefaultBundle(a.values.count("--bundle") ? a.values["--bundle"] : "");
  auto predictor = cranio::Predictor::Create(cfg);
  if (same_person) {  // one skull from all the photos (cli.py _predict_person): any unreadable input is an error
    std::string unsupported;
    for (const auto& o : {std::make_pair("--parts", parts), std::make_pair("--overlay", overlay),
                          std::make_pair("--render", !views.empty())})
      if (o.second) unsupported += (unsupported.empty() ? "" : ", ") + std::string(o.first);
    if (!unsupported.empty())
      throw UsageError("--same-person writes one skull and its JSON; " + unsupported + " not supported with it");
    std::vector<cranio_io::DecodedImage> imgs;
    std::vector<cranio::PersonInput> inputs;
    std::size_t k = 0;
    for (const Item& item : items) {
      if (!item.problem.empty()) {
        std::fprintf(stderr, "cranio predict: %s: %s\n", item.path.c_str(), item.problem.c_str());
        return kExitUnreadable;
      }
      const std::string& f = files[k++];
      if (kScanExts.count(Lower(Suffix(BaseName(f)))))
        throw UsageError("--same-person takes photos only, " + f + " is a scan");
      try {
        imgs.push_back(cranio_io::ReadImageFile(f));
      } catch (const std::exception& e) {
        std::fprintf(stderr, "cranio predict: %s\n", e.what());
        return kExitUnreadable;
      }
      inputs.push_back({f, imgs.back().width, imgs.back().height});
    }
    std::vector<cranio::ImageView> image_views;
    for (const auto& im : imgs) image_views.push_back(im.View());
    cranio::PersonResult res;
    try {
      cranio::PersonOptions person_options;
      person_options.joint_fit = joint;
      res = predictor->PredictPerson(image_views, person_options);
    } catch (const cranio::Error& e) {
      if (e.code() != cranio::ErrorCode::kNoFace) throw;
      std::fprintf(stderr, "cranio predict: %s\n", e.what());
      return kExitNoFace;
    }
    const std::string skull = "person.skull." + ext;
    for (const std::string& n : {skull, std::string("person.json")})
      if (is_input(n)) throw UsageError("refusing to run: output " + Join(outdir, n) + " would overwrite an input file");
    const std::string doc = cranio::PersonJson(inputs, predictor->bundle_info(), res, skull, 1) + "\n";
    MakeDirs(outdir);
    WriteAtomic(Join(outdir, skull), res.skull.ToBytes(ext));
    WriteAtomic(Join(outdir, "person.json"), doc);  // last: it names the skull
    if (!quiet) {
      for (std::size_t i = 0; i < res.views.size(); ++i)
        if (!res.views[i].used)
          std::fprintf(stderr, "cranio predict: %s: not used: %s\n", inputs[i].name.c_str(), res.views[i].reason.c_str());
      if (res.joint_mahalanobis2 >= 0 && res.combination == "mean")
        std::fprintf(stderr,
                     "cranio predict: --joint: the joint fit was not kept (Mahalanobis\xC2\xB2 %.1f > %.1f); the views' "
                     "average is used\n",
                     res.joint_mahalanobis2, res.joint_max_mahalanobis2);
      std::fprintf(stderr, "cranio predict: one skull from %d/%zu photos; outputs in %s\n", res.num_used(),
                   inputs.size(), PyPath(outdir).c_str());
    }
    if (json_out)
      std::printf("%s\n", cranio::PersonJson(inputs, predictor->bundle_info(), res, skull, -1).c_str()), std::fflush(stdout);
    return kExitOk;
  }
  MakeDirs(outdir);

  Progress progress{int(items.size()), quiet, bool(isatty(2))};
  int n_unreadable = 0, n_noface = 0, n_output = 0, count = 0;
  std::size_t fi = 0;
  for (const Item& item : items) {
    ++count;
    if (!item.problem.empty()) {
      ++n_unreadable;
      progress.Problem(item.path, item.problem);
      progress.Item(count, item.path, "skipped");
      if (json_out) std::printf("%s\n", cranio_tools::ErrorJson(item.path, item.problem).c_str()), std::fflush(stdout);
      continue;
    }
    const std::string& f = files[fi];
    const std::string& name = names[fi];
    const std::size_t self = fi++;
    auto t0 = std::chrono::steady_clock::now();
    std::size_t nf = 0;
    try {
      const bool is_scan = kScanExts.count(Lower(Suffix(BaseName(f)))) > 0;
      cranio_io::DecodedImage img;
      std::vector<cranio::Face> faces;
      if (is_scan) {
        const cranio_io::ScanMesh mesh = cranio_io::ReadMeshFile(f);
        cranio::MeshView view = cranio::MeshView::Double(mesh.vertices.data(), mesh.num_vertices(),
                                                         mesh.faces.empty() ? nullptr : mesh.faces.data(), mesh.num_faces());
        view.name = f;
        faces = predictor->PredictScan(view, scan_units);
        for (const auto& face : faces)  // a face far outside the model's prior: the skull is a guess, say so
          if (!face.scan_fit.plausible)
            std::fprintf(stderr, "cranio predict: warning: %s: the fitted face is implausible (shape Mahalanobis distance "
                         "%.1f > %.1f); the skull may be wrong\n", f.c_str(), face.scan_fit.mahalanobis,
                         face.scan_fit.mahalanobis_limit);
      } else {
        static const std::set<std::string> kVideoExts = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"};
        if (kVideoExts.count(Lower(Suffix(BaseName(f)))))  // as cli.py's video input, which C++ does not decode
          throw std::runtime_error(f + ": a video: the C++ runtime has no video decoder (the Python CLI reads "
                                   "videos; an app decodes frames and calls Predictor::PredictPerson)");
        img = cranio_io::ReadImageFile(f);
        faces = predictor->Predict(img.View());
      }
      // All of this input's files, named and checked before the first is written.
      std::vector<std::pair<std::string, std::string>> writes;  // (file name, bytes)
      std::vector<cranio_tools::FaceOutputs> outputs;
      for (std::size_t i = 0; i < faces.size(); ++i) {
        std::string base = faces.size() == 1 ? name : name + ".face" + std::to_string(i);
        cranio_tools::FaceOutputs rec;
        if (!faces[i].has_skull) {  // --landmarks-only / --no-skull: nothing but the JSON entry
          rec.skull.clear();
          outputs.push_back(rec);
          continue;
        }
        rec.skull = base + ".skull." + ext;
        writes.emplace_back(rec.skull, faces[i].skull.ToBytes(ext));
        if (parts) {
          rec.with_parts = true;
          for (const auto& pm : faces[i].skull.SplitParts()) {
            std::string pn = base + ".skull." + pm.first + "." + ext;
            writes.emplace_back(pn, pm.second.ToBytes(ext));
            rec.parts.emplace_back(pm.first, pn);
          }
        }
        if (!views.empty()) {  // the skull alone from standard views, in the head frame (scans too)
          const cranio::Mesh head = cranio_cli::SkullInHeadFrame(faces[i]);
          for (const auto& v : views) {
            std::string vn = base + ".skull_" + v + ".png";
            std::vector<uint8_t> px = cranio_cli::RenderView(head, v, 512);
            writes.emplace_back(vn, cranio_io::EncodePngRGB8(px.data(), 512, 512));
            rec.render.emplace_back(v, vn);
          }
        }
        outputs.push_back(rec);
      }
      cranio_tools::ResultInput doc_in{f, is_scan ? "scan" : "image", img.width, img.height, ""};
      if (overlay && !is_scan) {  // the photo as the Python runtime loads it (RGB8, full size), skulls drawn over it
        cranio::PreparedImage rgb = cranio::PrepareImage(img.View(), INT_MAX);
        std::vector<uint8_t> drawn = cranio_cli::RenderOverlay(rgb.data, rgb.width, rgb.height, faces, overlay_mode);
        doc_in.overlay = name + ".overlay.png";
        writes.emplace_back(doc_in.overlay, cranio_io::EncodePngRGB8(drawn.data(), rgb.width, rgb.height));
      }
      const auto& info = predictor->bundle_info();
      writes.emplace_back(name + ".json", cranio_tools::ResultJson(doc_in, info, faces, outputs, 1) + "\n");  // last: it names the others
      for (const auto& w : writes) {
        if (is_input(w.first)) throw OutputError("refusing to overwrite input file " + Join(outdir, w.first));
        auto c = claimed.find(Lower(w.first));
        if (c != claimed.end() && c->second != self)
          throw OutputError("output " + Join(outdir, w.first) + " is also an output of " + files[c->second] +
                            " (rename one of the two inputs); nothing written for this input");
      }
      for (const auto& w : writes) claimed.emplace(Lower(w.first), self);
      for (const auto& w : writes) WriteAtomic(Join(outdir, w.first), w.second);
      if (json_out) std::printf("%s\n", cranio_tools::ResultJson(doc_in, info, faces, outputs, -1).c_str()), std::fflush(stdout);
      nf = faces.size();
    } catch (const OutputError& e) {  // the input was fine; its outputs could not be written
      ++n_output;
      progress.Problem(f, e.what());
      progress.Item(count, BaseName(f), "outputs not written");
      if (json_out) std::printf("%s\n", cranio_tools::ErrorJson(f, e.what()).c_str()), std::fflush(stdout);
      continue;
    } catch (const cranio::Error& e) {  // a scan with no face in it: exit 3 with the reason; others as below
      if (e.code() != cranio::ErrorCode::kNoFace) {
        ++n_unreadable;
        progress.Problem(f, e.what());
        progress.Item(count, BaseName(f), "could not be read");
      } else {
        ++n_noface;
        progress.Problem(f, e.what());
        progress.Item(count, BaseName(f), "no face");
      }
      if (json_out) std::printf("%s\n", cranio_tools::ErrorJson(f, e.what()).c_str()), std::fflush(stdout);
      continue;
    } catch (const std::exception& e) {  // bad file, or a model failing on it: report and keep going
      ++n_unreadable;
      progress.Problem(f, e.what());
      progress.Item(count, BaseName(f), "could not be read");
      if (json_out) std::printf("%s\n", cranio_tools::ErrorJson(f, e.what()).c_str()), std::fflush(stdout);
      continue;
    }
    if (nf == 0) ++n_noface;
    double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    char msg[96];
    std::snprintf(msg, sizeof msg, "%zu face%s (%.0f ms)", nf, nf != 1 ? "s" : "", ms);
    progress.Item(count, BaseName(f), msg);
  }
  if (!quiet) {
    int total = int(items.size());
    std::fprintf(stderr, "cranio predict: %d/%d inputs with a face, %d without, %d unreadable%s; outputs in %s\n",
                 total - n_unreadable - n_noface - n_output, total, n_noface, n_unreadable,
                 n_output ? (", " + std::to_string(n_output) + " with outputs not written").c_str() : "", PyPath(outdir).c_str());
  }
  if (n_output) return kExitOutput;
  if (n_unreadable) return kExitUnreadable;
  if (n_noface) return kExitNoFace;
  return kExitOk;
}

// --- info ------------------------------------------------------------------------------------------
std::string Fixed(double v, int prec) {
  char b[64];
  std::snprintf(b, sizeof b, "%.*f", prec, v);
  return b;
}

int Info(int argc, char** argv) {
  Args a = Parse(argc, argv, 2, {"--bundle"}, {"--json"});
  std::string path = DefaultBundle(a.values.count("--bundle") ? a.values["--bundle"] : "");
  cranio::BundleInfo b = cranio::InspectBundle(path);
  Json m = Json::parse(b.manifest_json);
  Json models = Json::object();
  for (const auto& mi : b.models) {
    Json spec = m["models"][mi.name];
    Json d = Json::object();
    d["file"] = mi.file;
    d["bytes"] = mi.bytes;
    d["sha256"] = mi.sha256;
    for (const char* io : {"inputs", "outputs"}) {
      Json l = Json::array();
      for (const auto& t : spec[io]) l.push_back(Json::object({{"name", t["name"]}, {"dtype", t["dtype"]}, {"shape", t["shape"]}}));
      d[io] = l;
    }
    d["license"] = mi.license;
    d["version"] = mi.version;
    d["description"] = mi.description;
    models[mi.name] = d;
  }
  Json arrays = Json::object();
  for (const auto& ai : b.arrays) arrays[ai.name] = Json::object({{"file", ai.file}, {"dtype", ai.dtype}, {"shape", ai.shape}});
  Json s = Json::object();
  s["name"] = b.name;
  s["version"] = b.version;
  s["source"] = PyPath(b.path);
  s["description"] = m.value("description", Json(""));
  s["schema_version"] = m["schema_version"];
  s["total_bytes"] = b.total_bytes;
  s["files"] = b.num_files;
  s["checksums"] = "ok";
  s["io_checked"] = "ok";
  s["thresholds"] = m.value("thresholds", Json::object());
  s["part_names"] = m["part_names"];
  s["models"] = models;
  s["arrays"] = arrays;
  s["licenses"] = m.value("licenses", Json::array());
  if (a.flags.count("--json")) {
    std::printf("%s\n", Dump(s, 1).c_str());
    return kExitOk;
  }
  std::printf("bundle %s %s  (%s)\n  %s\n", b.name.c_str(), b.version.c_str(), PyPath(b.path).c_str(),
              s["description"].is_string() ? s["description"].get<std::string>().c_str() : "");
  std::printf("  %d files, %s MB; SHA-256 and byte counts: ok; model I/O vs ONNX Runtime: ok\n", b.num_files,
              Fixed(double(b.total_bytes) / 1e6, 2).c_str());
  std::string th = "{";  // as the Python CLI prints its dict (the text need not equal it byte for byte)
  for (auto it = s["thresholds"].begin(); it != s["thresholds"].end(); ++it)
    th += (th.size() > 1 ? ", '" : "'") + it.key() + "': " + Text(it.value());
  th += "}";
  std::printf("  thresholds: %s\n  parts: ", th.c_str());
  for (std::size_t i = 0; i < b.part_names.size(); ++i) std::printf("%s%s", i ? ", " : "", b.part_names[i].c_str());
  std::printf("\nmodels:\n");
  for (const auto& mi : b.models) {
    std::printf("  %-16s %-22s %8s MB  sha256 %s…  licence: %s\n", mi.name.c_str(), mi.file.c_str(),
                Fixed(double(mi.bytes) / 1e6, 3).c_str(), mi.sha256.substr(0, 12).c_str(),
                mi.license.empty() ? "-" : mi.license.c_str());
    for (const char* io : {"inputs", "outputs"}) {
      std::string line;
      for (const auto& t : models[mi.name][io])
        line += (line.empty() ? "" : ", ") + t["name"].get<std::string>() + " " + t["dtype"].get<std::string>() +
                Text(t["shape"]);
      std::printf("      %s %s\n", io == std::string("inputs") ? "in: " : "out:", line.c_str());
    }
  }
  std::printf("arrays:\n");
  for (const auto& ai : b.arrays) std::printf("  %-22s %-8s %s\n", ai.name.c_str(), ai.dtype.c_str(), Text(Json(ai.shape)).c_str());
  std::printf("licences:\n");
  for (const auto& lic : s["licenses"]) {
    auto str = [&](const char* k, const char* d) { return lic.contains(k) && lic[k].is_string() ? lic[k].get<std::string>() : std::string(d); };
    std::printf("  %s: %s — %s%s\n", str("component", "?").c_str(), str("license", "?").c_str(), str("credit", "").c_str(),
                lic.contains("url") && lic["url"].is_string() ? (" <" + lic["url"].get<std::string>() + ">").c_str() : "");
  }
  return kExitOk;
}

// --- bench -----------------------------------------------------------------------------------------
double Percentile(std::vector<double> v, double q) {  // numpy's default (linear) interpolation
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  double pos = q / 100.0 * double(v.size() - 1);
  std::size_t lo = std::size_t(std::floor(pos)), hi = std::min(lo + 1, v.size() - 1);
  return v[lo] + (v[hi] - v[lo]) * (pos - double(lo));
}

// As cranio.bench.machine_info: the first processor's model name, family, model and clock (a VM's "AMD EPYC"
// can be a Zen 1 at 2.0 GHz or a Zen 3 at 2.45 GHz; timings compare only on the same one).
Json Machine() {
  std::map<std::string, std::string> info;
  std::ifstream ci("/proc/cpuinfo");
  for (std::string line; std::getline(ci, line) && !line.empty();) {
    const std::size_t colon = line.find(':');
    if (colon == std::string::npos) continue;
    std::string key = line.substr(0, colon);
    while (!key.empty() && (key.back() == ' ' || key.back() == '\t')) key.pop_back();
    const std::size_t v = line.find_first_not_of(' ', colon + 1);
    info.emplace(key, v == std::string::npos ? "" : line.substr(v));
  }
  struct utsname u;
  uname(&u);
  Json m = Json::object();
  m["cpu"] = info["model name"];
  for (const auto& [key, name] : {std::pair<const char*, const char*>{"cpu family", "cpu_family"}, {"model", "cpu_model"},
                                   {"cpu MHz", "cpu_mhz"}})
    if (info.count(key)) m[name] = info[key];
  m["logical_cpus"] = long(sysconf(_SC_NPROCESSORS_ONLN));
  m["machine"] = u.machine;
  m["system"] = std::string(u.sysname) + " " + u.release;
#if defined(__clang__)
  m["compiler"] = std::string("clang ") + __clang_version__;
#elif defined(__GNUC__)
  m["compiler"] = std::string("gcc ") + __VERSION__;
#endif
  m["onnxruntime"] = cranio::OnnxRuntimeVersion();
  m["cranio"] = cranio::Version();
  return m;
}

int Bench(int argc, char** argv) {
  Args a = Parse(argc, argv, 2, {"--image", "--runs", "--warmup", "--bundle", "--threads", "--session-cache"},
               {"--full-range", "--json"});
  int runs = a.values.count("--runs") ? ToInt("--runs", a.values["--runs"]) : 50;
  int warmup = a.values.count("--warmup") ? ToInt("--warmup", a.values["--warmup"]) : 3;
  int threads = a.values.count("--threads") ? ToInt("--threads", a.values["--threads"]) : 1;
  if (runs < 1 || warmup < 0 || threads < 1 || threads > 256)
    throw UsageError("--runs must be >= 1, --threads in [1, 256], --warmup >= 0");
  std::string image = a.values.count("--image") ? a.values["--image"] : CRANIO_SAMPLE_IMAGE;
  if (image.empty() || !IsFile(image)) throw UsageError(image.empty() ? "no sample photo configured; pass --image" : image + ": file not found");
  cranio_io::DecodedImage img = cranio_io::ReadImageFile(image);
  cranio::PredictorOptions cfg;
  cfg.bundle_path = DefaultBundle(a.values.count("--bundle") ? a.values["--bundle"] : "");
  cfg.num_threads = threads;
  cfg.full_range = a.flags.count("--full-range") > 0;
  cfg.session_cache_dir = SessionCacheDir(a);
  using clock = std::chrono::steady_clock;
  auto ms = [](clock::time_point x, clock::time_point y) { return std::chrono::duration<double, std::milli>(y - x).count(); };
  auto t0 = clock::now();
  auto pred = cranio::Predictor::Create(cfg);
  auto t1 = clock::now();
  auto faces = pred->Predict(img.View());
  auto t2 = clock::now();
  for (int i = 0; i < warmup; ++i) pred->Predict(img.View());
  const char* names[] = {"prepare", "detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder"};
  std::vector<double> per[6], totals;
  for (int r = 0; r < runs; ++r) {
    cranio::StageTimings tm;
    auto s = clock::now();
    pred->Predict(img.View(), &tm);
    totals.push_back(ms(s, clock::now()));
    const double vals[6] = {tm.prepare, tm.detector, tm.landmarker, tm.face_fit, tm.skull_regressor, tm.skull_decoder};
    bool ran[6] = {true, true, !faces.empty(), !faces.empty(), !faces.empty(), !faces.empty()};
    for (int k = 0; k < 6; ++k)
      if (ran[k]) per[k].push_back(vals[k]);
  }
  struct rusage ru;
  getrusage(RUSAGE_SELF, &ru);
  Json r = Json::object();
  r["bundle"] = Json::object({{"name", pred->bundle_info().name}, {"version", pred->bundle_info().version},
                              {"source", PyPath(pred->bundle_info().path)}});
  r["image"] = Json::object({{"source", image}, {"size", Json::array({img.width, img.height})}, {"faces", faces.size()}});
  r["threads"] = threads;
  r["runs"] = runs;
  r["session_cache"] = cfg.session_cache_dir.empty() ? Json(nullptr) : Json(cfg.session_cache_dir);
  r["cold_start_ms"] = ms(t0, t2);
  r["load_ms"] = ms(t0, t1);
  r["first_predict_ms"] = ms(t1, t2);
  Json st = Json::object();
  for (int k = 0; k < 6; ++k)
    if (!per[k].empty()) st[names[k]] = Json::object({{"p50", Percentile(per[k], 50)}, {"p90", Percentile(per[k], 90)}});
  r["stages_ms"] = st;
  r["total_ms"] = Json::object({{"p50", Percentile(totals, 50)}, {"p90", Percentile(totals, 90)}});
  r["peak_rss_mb"] = double(ru.ru_maxrss) / 1024.0;
  r["machine"] = Machine();
  if (a.flags.count("--json")) {
    std::printf("%s\n", Dump(r, 1).c_str());
    return kExitOk;
  }
  std::printf("bundle %s %s  image %dx%d (%zu face(s))  threads %d  runs %d\n", pred->bundle_info().name.c_str(),
              pred->bundle_info().version.c_str(), img.width, img.height, faces.size(), threads, runs);
  std::printf("%-16s%10s%10s\n", "stage", "p50 ms", "p90 ms");
  for (auto it = st.begin(); it != st.end(); ++it)
    std::printf("%-16s%10.3f%10.3f\n", it.key().c_str(), it.value()["p50"].get<double>(), it.value()["p90"].get<double>());
  std::printf("%-16s%10.3f%10.3f\n", "total", Percentile(totals, 50), Percentile(totals, 90));
  const std::string cache = cfg.session_cache_dir.empty() ? "" : ", session cache " + cfg.session_cache_dir;
  std::printf("cold start %.1f ms (load %.1f + first predict %.1f%s)   peak RSS %.1f MB\n", ms(t0, t2), ms(t0, t1),
              ms(t1, t2), cache.c_str(), double(ru.ru_maxrss) / 1024.0);
  Json mach = r["machine"];
  std::string cpu = mach["cpu"].get<std::string>();
  if (mach.contains("cpu_family") && mach.contains("cpu_model"))
    cpu += ", family " + mach["cpu_family"].get<std::string>() + " model " + mach["cpu_model"].get<std::string>();
  if (mach.contains("cpu_mhz")) cpu += ", " + std::to_string(std::lround(std::atof(mach["cpu_mhz"].get<std::string>().c_str()))) + " MHz";
  std::printf("machine: %s (%ld logical CPUs), %s, %s, onnxruntime %s\n", cpu.c_str(),
              mach["logical_cpus"].get<long>(), mach["system"].get<std::string>().c_str(),
              mach.value("compiler", std::string("?")).c_str(), mach["onnxruntime"].get<std::string>().c_str());
  return kExitOk;
}

}  // namespace

int main(int argc, char** argv) {
  // `cranio-cli info | head`: a reader that goes away makes writes fail (EPIPE) instead of killing us.
  std::signal(SIGPIPE, SIG_IGN);
  if (argc < 2) {
    std::fputs(kUsage, stderr);
    std::fputs("cranio-cli: error: the following arguments are required: command\n", stderr);
    return kExitUsage;
  }
  std::string cmd = argv[1];
  if (cmd == "--version") {
    std::printf("cranio-cli %s (onnxruntime %s)\n", cranio::Version(), cranio::OnnxRuntimeVersion());
    return kExitOk;
  }
  if (cmd == "-h" || cmd == "--help") {
    std::fputs(kUsage, stdout);
    return kExitOk;
  }
  for (int i = 2; i < argc; ++i)
    if (std::string(argv[i]) == "-h" || std::string(argv[i]) == "--help") {
      std::fputs(kUsage, stdout);
      return kExitOk;
    }
  try {
    if (cmd == "predict") return Predict(argc, argv);
    if (cmd == "info") return Info(argc, argv);
    if (cmd == "bench") return Bench(argc, argv);
    std::fputs(kUsage, stderr);
    std::fprintf(stderr, "cranio-cli: error: argument command: invalid choice: '%s' (choose from 'predict', 'info', 'bench')\n",
                 cmd.c_str());
    return kExitUsage;
  } catch (const UsageError& e) {
    std::fputs(kUsage, stderr);
    std::fprintf(stderr, "cranio-cli %s: error: %s\n", cmd.c_str(), e.what());
    return kExitUsage;
  } catch (const OutputError& e) {  // e.g. an output directory that cannot be created
    std::fprintf(stderr, "cranio %s: error: %s\n", cmd.c_str(), e.what());
    return kExitOutput;
  } catch (const std::exception& e) {  // cranio::Error (bundle, config), image errors in bench, I/O
    std::fprintf(stderr, "cranio %s: error: %s\n", cmd.c_str(), e.what());
    return kExitUsage;
  }
}
