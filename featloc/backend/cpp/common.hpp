// featloc native kernels: what every translation unit shares (Eigen types, the error channel, the exported-symbol
// macro).  The kernels are split over several .cpp files so that the first-use build compiles them in parallel
// (featloc/_native.py); each includes only the Pinocchio headers it uses.
//
// Called through ctypes (featloc/_native.py) on C-contiguous float64 arrays; every matrix is row-major.
#pragma once

#include <Eigen/Core>

#include <exception>
#include <string>

// Built with -fvisibility=hidden: only the fl_* entry points are exported.
#define FL_API extern "C" __attribute__((visibility("default")))

namespace featloc_native {

using Eigen::Index;
using Vec = Eigen::VectorXd;
using Vec3 = Eigen::Vector3d;
using Mat = Eigen::MatrixXd;
using RMat = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using MapV = Eigen::Map<Vec>;
using CMapV = Eigen::Map<const Vec>;
using MapR = Eigen::Map<RMat>;
using CMapR = Eigen::Map<const RMat>;

inline void symmetrize_upper(Mat& M) { M.triangularView<Eigen::StrictlyLower>() = M.transpose(); }

// The last error message of this thread (fl_last_error; defined in robot.cpp).
extern thread_local std::string g_error;

// body() or -1 with the exception's message in g_error: no C++ exception crosses into ctypes.
template <class F>
int guarded(F&& body) {
  try {
    return body();
  } catch (const std::exception& e) {
    g_error = e.what();
  } catch (...) {
    g_error = "unknown C++ exception";
  }
  return -1;
}

}  // namespace featloc_native
