// featloc native kernels: the robot, the per-thread buffers and a mode's parameters, shared by the translation
// units that use Pinocchio (robot.cpp, dynamics.cpp).
// Mode parameters: [contact, tangent(3), normal(3), mu, eps, beta, gravity_compensation, kp(n), gain(n)].
#pragma once

#include "common.hpp"

#if __has_include(<pinocchio/multibody/model.hpp>)  // Pinocchio 3
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#else  // Pinocchio 4: one header for model and data
#include <pinocchio/multibody.hpp>
#endif
#include <Eigen/Cholesky>

#include <deque>
#include <vector>

namespace featloc_native {

constexpr auto LWA = pinocchio::LOCAL_WORLD_ALIGNED;
// Vectors passed to Pinocchio's algorithms as the Ref type its library is instantiated for
// (PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION): the call binds to libpinocchio's code instead of compiling it here.
using CRef = Eigen::Ref<const Vec>;

struct Robot {
  pinocchio::Model model, model_ng;  // model_ng: gravity-free copy for M^-1 J^T w by ABA at zero velocity
  pinocchio::FrameIndex fid = 0;
  int n = 0;
  int hessian = 2;  // how d(J e_j)/dq is formed: see choose_hessian_form
};

// Per-thread buffers (the 'data' of the model/data split).
struct Work {
  pinocchio::Data data, data_ng;
  Vec zero, tau, a0, b, a;
  pinocchio::Data::Matrix6x J6;
  Eigen::Matrix<double, 3, Eigen::Dynamic> J, v_dq, a_dq, a_dv, a_da, dJv;
  Mat Minv, dR_dq, dR_dv, dJTw, R, MinvR, sol, G;
  Vec dc, ej;
  std::vector<Eigen::Matrix<double, 3, Eigen::Dynamic>> dJ;  // d(J e_j)/dq, j = 0..n-1
  Eigen::LLT<Mat> llt;
  pinocchio::Data::Tensor3x H;
  Eigen::Matrix<double, 3, Eigen::Dynamic> Jp;
  // the kernels' temporaries, here so that a call allocates nothing: the state (q, v) a kernel passes on, the
  // KKT's Jn, accel_jacobians' friction-direction terms and its Schur complement's row
  Vec q, v, Jn, dvt_dq, JTt;
  Eigen::RowVectorXd coefs;
  double denom = 1.0;
  explicit Work(const Robot& r);  // robot.cpp
};

struct Mode {
  bool contact, gravity;
  Vec3 t, nrm;
  double mu, eps, beta;
  Vec kp, gain;
  Mode(const double* p, int n)
      : contact(p[0] != 0.0), gravity(p[10] != 0.0), t(p[1], p[2], p[3]), nrm(p[4], p[5], p[6]), mu(p[7]),
        eps(p[8]), beta(p[9]), kp(CMapV(p + 11, n)), gain(CMapV(p + 11 + n, n)) {}
};

struct Handle {
  Robot robot;
  std::deque<Work> works;  // one per thread (a deque: adding one moves none)
};

// Thread t's buffers, allocated on first use (robot.cpp).
Work& work(Handle* h, int t);

// What every per-mode entry point starts from: the robot, its sizes, the mode's parameters, thread 0's buffers.
struct Call {
  Handle* h;
  const Robot& r;
  const int n, nx;
  const Mode md;
  Work& w;
  Call(void* hp, const double* mode)
      : h(static_cast<Handle*>(hp)), r(h->robot), n(r.n), nx(2 * r.n), md(mode, r.n), w(work(h, 0)) {}
};

// How this robot forms d(J e_j)/dq (dynamics.cpp; Robot::hessian), using w, a fresh Work of r, as scratch.
int choose_hessian_form(Robot& r, Work& w);

}  // namespace featloc_native
