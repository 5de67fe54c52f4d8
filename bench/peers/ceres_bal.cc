// ceres_bal: solve one BAL problem with Ceres, the way Ceres' own BAL example sets it up, for
// bench/peers.py.
//
//   ceres_bal PROBLEM.txt [--linear-solver sparse_schur|iterative_schur] [--max-iterations 50]
//             [--function-tolerance 1e-6] [--gradient-tolerance 1e-10]
//             [--parameter-tolerance 1e-8] [--threads 2] [--eta 0.1]
//             [--sparse-library suite_sparse|eigen_sparse|cx_sparse] [--ordering user|automatic]
//             [--output PARAMS.bin] [--progress] [--fix-camera K]
//
// PROBLEM is a plain-text BAL file (the Python side decompresses .bz2 first). Every camera is
// one 9-vector (angle-axis, t, f, k1, k2) updated by plain addition, every point a 3-vector;
// the residual is Snavely's reprojection (camera looks down -z, p = -P[:2]/P[2],
// pixel = f (1 + k1 |p|^2 + k2 |p|^4) p) with automatic differentiation, no loss function,
// Levenberg-Marquardt. ITERATIVE_SCHUR uses the SCHUR_JACOBI preconditioner. With
// --ordering user (the default) points are eliminated first and cameras form the reduced
// system, as in Ceres' BAL example; 'automatic' lets Ceres choose.
//
// Writes the refined parameters to --output as raw little-endian float64 (9 per camera then
// 3 per point, BAL order) and prints one JSON line on stdout with Ceres' own initial and final
// cost, iterations, solve seconds (Summary::total_time_in_seconds), termination and the
// process's peak resident set size (VmHWM from /proc/self/status).

#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

namespace {

struct BALProblem {
  int num_cameras = 0;
  int num_points = 0;
  int num_observations = 0;
  std::vector<int> camera_index;
  std::vector<int> point_index;
  std::vector<double> observations;  // 2 per observation
  std::vector<double> parameters;    // 9 per camera, then 3 per point

  double* camera(int i) { return parameters.data() + 9 * i; }
  double* point(int j) { return parameters.data() + 9 * num_cameras + 3 * j; }
};

[[noreturn]] void Fail(const std::string& message) {
  std::cerr << "ceres_bal: " << message << std::endl;
  std::exit(2);
}

BALProblem Read(const std::string& path) {
  std::ifstream in(path);
  if (!in) Fail("cannot open " + path);
  BALProblem p;
  if (!(in >> p.num_cameras >> p.num_points >> p.num_observations) || p.num_cameras <= 0 ||
      p.num_points <= 0 || p.num_observations <= 0) {
    Fail(path + ": bad header (expected num_cameras num_points num_observations)");
  }
  p.camera_index.resize(p.num_observations);
  p.point_index.resize(p.num_observations);
  p.observations.resize(2 * p.num_observations);
  for (int k = 0; k < p.num_observations; ++k) {
    if (!(in >> p.camera_index[k] >> p.point_index[k] >> p.observations[2 * k] >>
          p.observations[2 * k + 1])) {
      Fail(path + ": truncated or malformed observation " + std::to_string(k));
    }
    if (p.camera_index[k] < 0 || p.camera_index[k] >= p.num_cameras || p.point_index[k] < 0 ||
        p.point_index[k] >= p.num_points) {
      Fail(path + ": index out of range in observation " + std::to_string(k));
    }
  }
  p.parameters.resize(9 * static_cast<size_t>(p.num_cameras) + 3 * static_cast<size_t>(p.num_points));
  for (size_t i = 0; i < p.parameters.size(); ++i) {
    if (!(in >> p.parameters[i])) Fail(path + ": truncated parameter block (value " + std::to_string(i) + ")");
  }
  return p;
}

// Snavely's reprojection error, written out for this program.
class SnavelyResidual {
 public:
  SnavelyResidual(double u, double v) : u_(u), v_(v) {}

  template <typename T>
  bool operator()(const T* const camera, const T* const point, T* residual) const {
    T P[3];
    ceres::AngleAxisRotatePoint(camera, point, P);
    P[0] += camera[3];
    P[1] += camera[4];
    P[2] += camera[5];
    const T x = -P[0] / P[2];
    const T y = -P[1] / P[2];
    const T r2 = x * x + y * y;
    const T scale = camera[6] * (T(1.0) + r2 * (camera[7] + camera[8] * r2));
    residual[0] = scale * x - T(u_);
    residual[1] = scale * y - T(v_);
    return true;
  }

  static ceres::CostFunction* Create(double u, double v) {
    return new ceres::AutoDiffCostFunction<SnavelyResidual, 2, 9, 3>(new SnavelyResidual(u, v));
  }

 private:
  double u_, v_;
};

std::string JsonEscape(const std::string& s) {
  std::string out;
  for (char c : s) {
    switch (c) {
      case '"': out += "\\\""; break;
      case '\\': out += "\\\\"; break;
      case '\n': out += "\\n"; break;
      case '\t': out += "\\t"; break;
      default:
        if (static_cast<unsigned char>(c) < 0x20) {
          char buf[8];
          std::snprintf(buf, sizeof buf, "\\u%04x", c);
          out += buf;
        } else {
          out += c;
        }
    }
  }
  return out;
}

std::string Number(double x) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.17g", x);
  return buf;
}

// This process's resident-set high-water mark (VmHWM, KiB) from /proc, or -1.
long PeakRssKib() {
  std::ifstream status("/proc/self/status");
  std::string line;
  while (std::getline(status, line)) {
    if (line.rfind("VmHWM:", 0) == 0) return std::strtol(line.c_str() + 6, nullptr, 10);
  }
  return -1;
}

void Usage() {
  std::cerr << "usage: ceres_bal PROBLEM.txt [--linear-solver sparse_schur|iterative_schur]\n"
               "         [--max-iterations N] [--function-tolerance X] [--gradient-tolerance X]\n"
               "         [--parameter-tolerance X] [--threads N] [--eta X]\n"
               "         [--sparse-library suite_sparse|eigen_sparse|cx_sparse]\n"
               "         [--ordering user|automatic] [--output PARAMS.bin] [--progress]\n"
               "         [--fix-camera K]\n";
  std::exit(2);
}

}  // namespace

int main(int argc, char** argv) {
  std::string path, output, linear_solver = "sparse_schur", ordering = "user", sparse_library;
  int max_iterations = 50, threads = 2;
  double function_tolerance = 1e-6, gradient_tolerance = 1e-10, parameter_tolerance = 1e-8, eta = 1e-1;
  bool progress = false;
  int fix_camera = -1;  // --fix-camera K holds camera K constant (a gauge anchor)
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) Fail(arg + " needs a value");
      return argv[++i];
    };
    auto number = [&]() -> double {
      const std::string s = value();
      char* end = nullptr;
      const double x = std::strtod(s.c_str(), &end);
      if (end == s.c_str() || *end != '\0') Fail(arg + ": not a number: " + s);
      return x;
    };
    if (arg == "--linear-solver") linear_solver = value();
    else if (arg == "--max-iterations") max_iterations = static_cast<int>(number());
    else if (arg == "--function-tolerance") function_tolerance = number();
    else if (arg == "--gradient-tolerance") gradient_tolerance = number();
    else if (arg == "--parameter-tolerance") parameter_tolerance = number();
    else if (arg == "--threads") threads = static_cast<int>(number());
    else if (arg == "--eta") eta = number();
    else if (arg == "--sparse-library") sparse_library = value();
    else if (arg == "--ordering") ordering = value();
    else if (arg == "--output") output = value();
    else if (arg == "--progress") progress = true;
    else if (arg == "--fix-camera") fix_camera = static_cast<int>(number());
    else if (arg == "-h" || arg == "--help") Usage();
    else if (!arg.empty() && arg[0] == '-') Fail("unknown option " + arg);
    else if (path.empty()) path = arg;
    else Usage();
  }
  if (path.empty()) Usage();

  BALProblem bal = Read(path);

  ceres::Problem problem;
  for (int k = 0; k < bal.num_observations; ++k) {
    problem.AddResidualBlock(SnavelyResidual::Create(bal.observations[2 * k], bal.observations[2 * k + 1]),
                             nullptr, bal.camera(bal.camera_index[k]), bal.point(bal.point_index[k]));
  }
  if (fix_camera >= 0) {
    if (fix_camera >= bal.num_cameras) Fail("--fix-camera is outside the cameras");
    problem.SetParameterBlockConstant(bal.camera(fix_camera));
  }

  ceres::Solver::Options options;
  if (linear_solver == "sparse_schur") {
    options.linear_solver_type = ceres::SPARSE_SCHUR;
  } else if (linear_solver == "iterative_schur") {
    options.linear_solver_type = ceres::ITERATIVE_SCHUR;
    options.preconditioner_type = ceres::SCHUR_JACOBI;
  } else {
    Fail("--linear-solver must be sparse_schur or iterative_schur, got " + linear_solver);
  }
  if (!sparse_library.empty() &&
      !ceres::StringToSparseLinearAlgebraLibraryType(sparse_library, &options.sparse_linear_algebra_library_type)) {
    Fail("unknown --sparse-library " + sparse_library);
  }
  options.minimizer_type = ceres::TRUST_REGION;
  options.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  options.max_num_iterations = max_iterations;
  options.function_tolerance = function_tolerance;
  options.gradient_tolerance = gradient_tolerance;
  options.parameter_tolerance = parameter_tolerance;
  options.num_threads = threads;
  options.eta = eta;
  options.minimizer_progress_to_stdout = false;
  options.logging_type = progress ? ceres::PER_MINIMIZER_ITERATION : ceres::SILENT;
  if (ordering == "user") {
    auto groups = std::make_shared<ceres::ParameterBlockOrdering>();
    for (int j = 0; j < bal.num_points; ++j) groups->AddElementToGroup(bal.point(j), 0);
    for (int i = 0; i < bal.num_cameras; ++i) groups->AddElementToGroup(bal.camera(i), 1);
    options.linear_solver_ordering = groups;
  } else if (ordering != "automatic") {
    Fail("--ordering must be user or automatic, got " + ordering);
  }
  std::string why;
  if (!options.IsValid(&why)) Fail("invalid solver options: " + why);

  ceres::Solver::Summary summary;
  ceres::Solve(options, &problem, &summary);
  if (progress) std::cerr << summary.FullReport() << std::endl;

  if (!output.empty()) {
    std::FILE* f = std::fopen(output.c_str(), "wb");
    if (!f) Fail("cannot write " + output);
    if (std::fwrite(bal.parameters.data(), sizeof(double), bal.parameters.size(), f) != bal.parameters.size()) {
      Fail("short write to " + output);
    }
    std::fclose(f);
  }

  std::ostringstream json;
  json << "{\"ceres_version\": \"" << CERES_VERSION_STRING << "\""
       << ", \"linear_solver\": \"" << ceres::LinearSolverTypeToString(summary.linear_solver_type_used) << "\""
       << ", \"preconditioner\": \"" << ceres::PreconditionerTypeToString(summary.preconditioner_type_used) << "\""
       << ", \"sparse_library\": \""
       << ceres::SparseLinearAlgebraLibraryTypeToString(summary.sparse_linear_algebra_library_type) << "\""
       << ", \"ordering\": \"" << ordering << "\""
       << ", \"schur_structure\": \"" << summary.schur_structure_used << "\""
       << ", \"threads\": " << summary.num_threads_used
       << ", \"eta\": " << Number(eta)
       << ", \"initial_cost\": " << Number(summary.initial_cost)
       << ", \"final_cost\": " << Number(summary.final_cost)
       << ", \"iterations\": " << (summary.num_successful_steps + summary.num_unsuccessful_steps)
       << ", \"successful_steps\": " << summary.num_successful_steps
       << ", \"unsuccessful_steps\": " << summary.num_unsuccessful_steps
       << ", \"linear_solves\": " << summary.num_linear_solves
       << ", \"solve_seconds\": " << Number(summary.total_time_in_seconds)
       << ", \"minimizer_seconds\": " << Number(summary.minimizer_time_in_seconds)
       << ", \"termination\": \"" << ceres::TerminationTypeToString(summary.termination_type) << "\""
       << ", \"message\": \"" << JsonEscape(summary.message) << "\""
       << ", \"peak_rss_kib\": " << PeakRssKib()
       << ", \"usable\": " << (summary.IsSolutionUsable() ? "true" : "false");
  // Per iteration (0: the initial state): seconds since Solve() was called, cost, accepted,
  // linear-solver iterations (CG steps for ITERATIVE_SCHUR).
  json << ", \"trace\": [";
  for (size_t i = 0; i < summary.iterations.size(); ++i) {
    const ceres::IterationSummary& it = summary.iterations[i];
    json << (i ? ", " : "") << "[" << Number(it.cumulative_time_in_seconds) << ", " << Number(it.cost) << ", "
         << (it.step_is_successful ? "true" : "false") << ", " << it.linear_solver_iterations << "]";
  }
  json << "]}";
  std::cout << json.str() << std::endl;
  return summary.IsSolutionUsable() ? 0 : 1;
}
