// featloc native kernels: the RK4 loops of the hybrid trajectory, the linearizations (D1f, D2f, D1^2f) and the
// adjoint sweeps, in C++ on Pinocchio's C++ API.  A line-by-line port of featloc/model/dynamics.py (ModeDynamics,
// FlightDynamics), featloc/model/hybrid.py (_integrate) and featloc/estimation/adjoints.py (the backward sweep and Phi); the
// Python code stays the reference, and tests/test_native.py compares the two to rounding.
//
// Called through ctypes (featloc/backend/native.py) on C-contiguous float64 arrays; every matrix is row-major.
// Mode parameters: [contact, tangent(3), normal(3), mu, eps, beta, gravity_compensation, kp(n), gain(n)].

#if __has_include(<pinocchio/multibody/model.hpp>)  // Pinocchio 3
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/serialization/model.hpp>
#else  // Pinocchio 4: umbrella headers
#include <pinocchio/multibody.hpp>
#include <pinocchio/serialization.hpp>
#endif
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/aba-derivatives.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/kinematics-derivatives.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/algorithm/rnea-derivatives.hpp>

#include <cmath>
#include <exception>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace {

using Eigen::Index;
using Vec = Eigen::VectorXd;
using Vec3 = Eigen::Vector3d;
using Mat = Eigen::MatrixXd;
using RMat = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using MapV = Eigen::Map<Vec>;
using CMapV = Eigen::Map<const Vec>;
using MapR = Eigen::Map<RMat>;
using CMapR = Eigen::Map<const RMat>;
constexpr auto LWA = pinocchio::LOCAL_WORLD_ALIGNED;

thread_local std::string g_error;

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
  double denom = 1.0;
  explicit Work(const Robot& r)
      : data(r.model), data_ng(r.model_ng), zero(Vec::Zero(r.n)), tau(r.n), a0(r.n), b(r.n), a(r.n),
        J6(6, r.n), J(3, r.n), v_dq(3, r.n), a_dq(3, r.n), a_dv(3, r.n), a_da(3, r.n),
        dJv(3, r.n), Minv(r.n, r.n), dR_dq(r.n, r.n), dR_dv(r.n, r.n), dJTw(r.n, r.n),
        R(r.n, 2 * r.n + 1), MinvR(r.n, 2 * r.n + 1), sol(r.n, 2 * r.n + 1), G(r.n, r.n), dc(2 * r.n + 1),
        ej(Vec::Zero(r.n)), dJ(r.n, Eigen::Matrix<double, 3, Eigen::Dynamic>(3, r.n)), llt(r.n), H(6, r.n, r.n),
        Jp(3, r.n) {}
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

void symmetrize_upper(Mat& M) { M.triangularView<Eigen::StrictlyLower>() = M.transpose(); }

// tau_c(q, v, t) without the gravity compensation: a compensated mode pairs the gravity-free model's h(q, v) with
// it, since tau_c - h = kp (q_d - q) - (kd + D) v - h_ng when tau_c carries + g(q) (one pass fewer).
void controller_torque(const Robot& r, const Mode& md, Work& w, const Vec& q, const Vec& v, const double* qd) {
  w.tau = md.kp.cwiseProduct(CMapV(qd, r.n) - q) - md.gain.cwiseProduct(v);
}

// h(q, v) to subtract from controller_torque's tau: the full model's, or the gravity-free one's when compensated.
const Vec& bias(const Robot& r, const Mode& md, Work& w, const Vec& q, const Vec& v) {
  return md.gravity ? pinocchio::nonLinearEffects(r.model_ng, w.data_ng, q, v)
                    : pinocchio::nonLinearEffects(r.model, w.data, q, v);
}

// Tip Jacobian, velocity and classical-acceleration drift at (q, v) (dynamics.py: _solve's first lines), from one
// kinematics pass: the joint Jacobians reuse its placements.
void tip_kinematics(const Robot& r, Work& w, const Vec& q, const Vec& v, Vec3& vel, Vec3& gamma) {
  pinocchio::forwardKinematics(r.model, w.data, q, v, w.zero);
  pinocchio::computeJointJacobians(r.model, w.data);
  w.J6.setZero();
  pinocchio::getFrameJacobian(r.model, w.data, r.fid, LWA, w.J6);
  w.J = w.J6.topRows<3>();
  vel = pinocchio::getFrameVelocity(r.model, w.data, r.fid, LWA).linear();
  gamma = pinocchio::getFrameClassicalAcceleration(r.model, w.data, r.fid, LWA).linear();
}

// M(q)^-1 through the Cholesky factor of CRBA's M (n is small: the solves cost less than a second ABA).
void mass_factor(const Robot& r, Work& w, const Vec& q) {
  w.Minv = pinocchio::crba(r.model, w.data, q);
  symmetrize_upper(w.Minv);
  w.llt.compute(w.Minv);
}

// The KKT solution (a, lambda) given tau, h, the tip kinematics and M's factor; fills w.a0, w.b, w.a.
double kkt(const Mode& md, Work& w, const Vec& h, const Vec3& vel, const Vec3& gamma, double s, Vec& Jn) {
  const Vec3 wd = md.nrm - md.mu * s * md.t;
  Jn = w.J.transpose() * md.nrm;
  w.a0 = w.llt.solve(w.tau - h);
  w.b = w.llt.solve(w.J.transpose() * wd);
  w.denom = Jn.dot(w.b);
  const double lam = -(md.nrm.dot(gamma) + md.beta * md.nrm.dot(vel) + Jn.dot(w.a0)) / w.denom;
  w.a = w.a0 + lam * w.b;
  return lam;
}

// f's acceleration a(q, v, t) (dynamics.py: ModeDynamics._solve, FlightDynamics._solve).
void accel(const Robot& r, const Mode& md, Work& w, const Vec& q, const Vec& v, const double* qd) {
  controller_torque(r, md, w, q, v, qd);
  if (!md.contact) {
    if (md.gravity) w.tau += pinocchio::computeGeneralizedGravity(r.model, w.data, q);
    w.a = pinocchio::aba(r.model, w.data, q, v, w.tau);
    return;
  }
  Vec3 vel, gamma;
  tip_kinematics(r, w, q, v, vel, gamma);
  mass_factor(r, w, q);
  const Vec& h = bias(r, md, w, q, v);
  Vec Jn;
  kkt(md, w, h, vel, gamma, std::tanh(md.t.dot(vel) / md.eps), Jn);
}

// d(J e_j)/dq for every j: the point-velocity derivative for the unit velocity e_j, by one kinematics-derivative
// pass per joint (Pinocchio's LWA kinematic Hessian is not this point quantity).
void point_jacobian_derivatives_fkd(const Robot& r, Work& w, const Vec& q) {
  const auto& frame = r.model.frames[r.fid];
  for (int j = 0; j < r.n; ++j) {
    w.ej.setZero();
    w.ej[j] = 1.0;
    pinocchio::computeForwardKinematicsDerivatives(r.model, w.data, q, w.ej, w.zero);
    w.dJ[j].setZero();
    w.dJv.setZero();
    pinocchio::getPointVelocityDerivatives(r.model, w.data, frame.parentJoint, frame.placement, LWA, w.dJ[j],
                                           w.dJv);
  }
}

// The same from one pass: Pinocchio's WORLD kinematic Hessian H(:, a, b) of the spatial Jacobian columns S_a
// (at the world origin), moved to the tip point p by J_p,a = v_a + w_a x p, so that
// d J_p,j / dq_k = dv_j/dq_k + dw_j/dq_k x p + w_j x J_p,k.  `swap` reads H(:, b, a) instead: Pinocchio's index
// order is checked once per robot against the pass-per-joint version (Robot::hessian).
void point_jacobian_derivatives_hessian(const Robot& r, Work& w, const Vec& q, bool swap) {
  const int n = r.n;
  const auto& frame = r.model.frames[r.fid];
  pinocchio::computeJointJacobians(r.model, w.data, q);
  pinocchio::computeJointKinematicHessians(r.model, w.data);
  w.H.setZero();
  pinocchio::getJointKinematicHessian(r.model, w.data, frame.parentJoint, pinocchio::WORLD, w.H);
  const Vec3 p = (w.data.oMi[frame.parentJoint] * frame.placement).translation();
  const auto& S = w.data.J;
  for (int k = 0; k < n; ++k) w.Jp.col(k) = S.col(k).head<3>() + S.col(k).tail<3>().cross(p);
  for (int j = 0; j < n; ++j)
    for (int k = 0; k < n; ++k) {
      Vec3 dv, dw;
      for (int c = 0; c < 3; ++c) {
        dv[c] = swap ? w.H(c, k, j) : w.H(c, j, k);
        dw[c] = swap ? w.H(3 + c, k, j) : w.H(3 + c, j, k);
      }
      w.dJ[j].col(k) = dv + dw.cross(p) + Vec3(S.col(j).tail<3>()).cross(Vec3(w.Jp.col(k)));
    }
}

// The configuration-only parts of the KKT Jacobian, shared by the velocity perturbations of second_derivative:
// d(J e_j)/dq for every j and M's factor.
void configuration_terms(const Robot& r, Work& w, const Vec& q) {
  if (r.hessian == 2)
    point_jacobian_derivatives_fkd(r, w, q);
  else
    point_jacobian_derivatives_hessian(r, w, q, r.hessian == 1);
  mass_factor(r, w, q);
  w.Minv = w.llt.solve(Mat::Identity(r.n, r.n));
}

// Which way of forming d(J e_j)/dq this robot uses: the one-pass Hessian form in the index order that matches
// the pass-per-joint reference at a few configurations (0 or 1), else the reference itself (2).
int choose_hessian_form(Robot& r) {
  Work w(r);
  std::vector<Eigen::Matrix<double, 3, Eigen::Dynamic>> ref;
  for (int form = 0; form < 2; ++form) {
    bool ok = true;
    for (int trial = 0; trial < 3 && ok; ++trial) {
      const Vec q = Vec::LinSpaced(r.n, 0.3 + 0.2 * trial, -0.7 + 0.5 * trial);
      point_jacobian_derivatives_fkd(r, w, q);
      ref = w.dJ;
      point_jacobian_derivatives_hessian(r, w, q, form == 1);
      double scale = 1e-300, err = 0.0;
      for (int j = 0; j < r.n; ++j) {
        scale = std::max(scale, ref[j].cwiseAbs().maxCoeff());
        err = std::max(err, (w.dJ[j] - ref[j]).cwiseAbs().maxCoeff());
      }
      ok = err <= 1e-12 * std::max(scale, 1.0);
    }
    if (ok) return form;
  }
  return 2;
}

// (a, da/dq, da/dv, da/dt) by implicit differentiation of the KKT system (dynamics.py: _accel_jacobians);
// `reuse`: configuration_terms were computed at this q.
void accel_jacobians(const Robot& r, const Mode& md, Work& w, const Vec& q, const Vec& v, const double* qd,
                     const double* qd_dot, Eigen::Ref<Mat> da_dq, Eigen::Ref<Mat> da_dv, Eigen::Ref<Vec> da_dt,
                     bool reuse = false) {
  const int n = r.n;
  const CMapV qdd(qd_dot, n);
  controller_torque(r, md, w, q, v, qd);
  if (!md.contact) {
    w.G.setZero();
    if (md.gravity) {
      w.tau += pinocchio::computeGeneralizedGravity(r.model, w.data, q);
      pinocchio::computeGeneralizedGravityDerivatives(r.model, w.data, q, w.G);
    }
    w.a = pinocchio::aba(r.model, w.data, q, v, w.tau);
    pinocchio::computeABADerivatives(r.model, w.data, q, v, w.tau);
    w.Minv = w.data.Minv;
    symmetrize_upper(w.Minv);
    w.G.diagonal() -= md.kp;  // d tau / dq
    da_dq = w.data.ddq_dq + w.Minv * w.G;
    da_dv = w.data.ddq_dv - w.Minv * md.gain.asDiagonal();
    da_dt = w.Minv * md.kp.cwiseProduct(qdd);
    return;
  }
  if (!reuse) configuration_terms(r, w, q);
  Vec3 vel, gamma;
  tip_kinematics(r, w, q, v, vel, gamma);
  const double s = std::tanh(md.t.dot(vel) / md.eps);
  const Vec3 wd = md.nrm - md.mu * s * md.t;
  Vec Jn;
  const double lam = kkt(md, w, bias(r, md, w, q, v), vel, gamma, s, Jn);
  // d(M a + h)/dx at fixed a (gravity-free when compensated: the controller's g cancels it), then the
  // controller and damping
  if (md.gravity) {
    pinocchio::computeRNEADerivatives(r.model_ng, w.data_ng, q, v, w.a);
    w.dR_dq = w.data_ng.dtau_dq;
    w.dR_dv = w.data_ng.dtau_dv;
  } else {
    pinocchio::computeRNEADerivatives(r.model, w.data, q, v, w.a);
    w.dR_dq = w.data.dtau_dq;
    w.dR_dv = w.data.dtau_dv;
  }
  w.dR_dv.diagonal() += md.gain;
  w.dR_dq.diagonal() += md.kp;
  // the tip's point classical acceleration and velocity derivatives
  const auto& frame = r.model.frames[r.fid];
  pinocchio::computeForwardKinematicsDerivatives(r.model, w.data, q, v, w.a);
  w.v_dq.setZero(); w.a_dq.setZero(); w.a_dv.setZero(); w.a_da.setZero();
  pinocchio::getPointClassicAccelerationDerivatives(r.model, w.data, frame.parentJoint, frame.placement, LWA,
                                                    w.v_dq, w.a_dq, w.a_dv, w.a_da);
  for (int j = 0; j < n; ++j) w.dJTw.row(j) = wd.transpose() * w.dJ[j];  // d(J^T w)/dq at fixed w
  // friction direction varies with the tangential velocity: dw = -mu s'(v_t) dv_t t
  const double ds = (1.0 - s * s) / md.eps;
  const Vec dvt_dq = w.v_dq.transpose() * md.t, dvt_dv = w.J.transpose() * md.t;
  const Vec JTt = w.J.transpose() * md.t;
  const double coef = lam * md.mu * ds;
  w.dR_dq -= lam * w.dJTw - coef * JTt * dvt_dq.transpose();
  w.dR_dv += coef * JTt * dvt_dv.transpose();
  // constraint row c = n.(J a + gamma) + beta n.(J v); implicit differentiation by the Schur complement
  w.R.leftCols(n) = w.dR_dq;
  w.R.middleCols(n, n) = w.dR_dv;
  w.R.col(2 * n) = -md.kp.cwiseProduct(qdd);
  w.dc.head(n) = (w.a_dq + md.beta * w.v_dq).transpose() * md.nrm;
  w.dc.segment(n, n) = (w.a_dv + md.beta * w.J).transpose() * md.nrm;
  w.dc[2 * n] = 0.0;
  w.MinvR.noalias() = w.Minv * w.R;
  const Eigen::RowVectorXd coefs = (Jn.transpose() * w.MinvR - w.dc.transpose()) / w.denom;
  w.sol = w.b * coefs - w.MinvR;
  da_dq = w.sol.leftCols(n);
  da_dv = w.sol.middleCols(n, n);
  da_dt = w.sol.col(2 * n);
}

// A = D1f (nx, nx), ft = D2f (nx) into row-major buffers.
void linearize_point(const Robot& r, const Mode& md, Work& w, const double* x, const double* qd,
                     const double* qd_dot, double* A, double* ft, Mat& dq, Mat& dv, Vec& dt) {
  const int n = r.n, nx = 2 * n;
  const Vec q = CMapV(x, n), v = CMapV(x + n, n);
  accel_jacobians(r, md, w, q, v, qd, qd_dot, dq, dv, dt);
  MapR Am(A, nx, nx);
  Am.setZero();
  Am.topRightCorner(n, n).setIdentity();
  Am.bottomLeftCorner(n, n) = dq;
  Am.bottomRightCorner(n, n) = dv;
  if (ft) {
    MapV f(ft, nx);
    f.head(n).setZero();
    f.tail(n) = dt;
  }
}

// D1^2 a: T[j, k, l] (n, nx, nx) by differences of the analytic Jacobian (dynamics.py: second_derivative).
void second_derivative(const Robot& r, const Mode& md, Work& w, const double* x, const double* qd,
                       const double* qd_dot, const Mat& dq0, const Mat& dv0, bool central, double fd_step,
                       double* Tout) {
  const int n = r.n, nx = 2 * n;
  Mat dqp(n, n), dvp(n, n), dqm(n, n), dvm(n, n);
  Vec dt(n);
  std::vector<double> Tb(static_cast<size_t>(n) * nx * nx);
  auto T = [&](int j, int k, int l) -> double& { return Tb[(static_cast<size_t>(j) * nx + k) * nx + l]; };
  Vec xp = CMapV(x, nx);
  // the velocity perturbations (k >= n) share q, so they go first and reuse its configuration terms, which the
  // caller's linearize_point has just left in w
  for (int k = nx - 1; k >= 0; --k) {
    const bool reuse = md.contact && k >= n;
    const double hk = (central ? fd_step : fd_step * 0.3) * std::max(1.0, std::abs(x[k]));
    xp = CMapV(x, nx);
    xp[k] += hk;
    accel_jacobians(r, md, w, xp.head(n), xp.tail(n), qd, qd_dot, dqp, dvp, dt, reuse);
    if (central) {
      Vec xm = CMapV(x, nx);
      xm[k] -= hk;
      accel_jacobians(r, md, w, xm.head(n), xm.tail(n), qd, qd_dot, dqm, dvm, dt, reuse);
      for (int j = 0; j < n; ++j)
        for (int l = 0; l < n; ++l) {
          T(j, l, k) = (dqp(j, l) - dqm(j, l)) / (2 * hk);
          T(j, n + l, k) = (dvp(j, l) - dvm(j, l)) / (2 * hk);
        }
    } else {
      for (int j = 0; j < n; ++j)
        for (int l = 0; l < n; ++l) {
          T(j, l, k) = (dqp(j, l) - dq0(j, l)) / hk;
          T(j, n + l, k) = (dvp(j, l) - dv0(j, l)) / hk;
        }
    }
  }
  for (int j = 0; j < n; ++j)
    for (int k = 0; k < nx; ++k)
      for (int l = 0; l < nx; ++l)
        Tout[(static_cast<size_t>(j) * nx + k) * nx + l] = 0.5 * (T(j, k, l) + T(j, l, k));
}

template <class F>
void parallel_for(int count, int threads, F&& body) {
  threads = std::max(1, std::min(threads, count));
  if (threads == 1) {
    body(0, 0, count);
    return;
  }
  std::vector<std::thread> pool;
  std::vector<std::exception_ptr> errors(threads);
  for (int t = 0; t < threads; ++t) {
    const int lo = count * t / threads, hi = count * (t + 1) / threads;
    pool.emplace_back([&, t, lo, hi] {
      try {
        body(t, lo, hi);
      } catch (...) {
        errors[t] = std::current_exception();
      }
    });
  }
  for (auto& th : pool) th.join();
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
}

struct Handle {
  Robot robot;
  std::vector<Work> works;  // one per thread
};

Work& work(Handle* h, int t) {
  while (static_cast<int>(h->works.size()) <= t) h->works.emplace_back(h->robot);
  return h->works[t];
}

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

}  // namespace

extern "C" {

const char* fl_last_error() { return g_error.c_str(); }

void* fl_robot_new(const char* serialized, long tip_frame_id) {
  Handle* h = nullptr;
  const int rc = guarded([&] {
    h = new Handle();
    h->robot.model.loadFromString(std::string(serialized));
    h->robot.model_ng = h->robot.model;
    h->robot.model_ng.gravity.setZero();
    h->robot.fid = static_cast<pinocchio::FrameIndex>(tip_frame_id);
    h->robot.n = h->robot.model.nv;
    if (h->robot.model.nq != h->robot.model.nv) throw std::runtime_error("native kernels need nq == nv");
    if (tip_frame_id < 0 || tip_frame_id >= static_cast<long>(h->robot.model.nframes))
      throw std::runtime_error("tip frame id out of range");
    h->robot.hessian = choose_hessian_form(h->robot);
    work(h, 0);
    return 0;
  });
  if (rc != 0) {
    delete h;
    return nullptr;
  }
  return h;
}

void fl_robot_free(void* h) { delete static_cast<Handle*>(h); }

long fl_robot_nv(void* h) { return static_cast<Handle*>(h)->robot.n; }

// 0/1: d(J e_j)/dq from the kinematic Hessian (in one index order or the other), 2: one pass per joint.
long fl_robot_hessian_form(void* h) { return static_cast<Handle*>(h)->robot.hessian; }

// One mode's acceleration and its Jacobians at a single state (tests; the Python path's counterpart).
int fl_point(void* hp, const double* mode, const double* x, const double* qd, const double* qd_dot, double* f,
             double* A, double* ft, double* T, int central, double fd_step) {
  return guarded([&] {
    Call c(hp, mode);
    accel(c.r, c.md, c.w, CMapV(x, c.n), CMapV(x + c.n, c.n), qd);
    MapV(f, c.nx) << CMapV(x + c.n, c.n), c.w.a;
    if (A) {
      Mat dq(c.n, c.n), dv(c.n, c.n);
      Vec dt(c.n);
      linearize_point(c.r, c.md, c.w, x, qd, qd_dot, A, ft, dq, dv, dt);
      if (T) second_derivative(c.r, c.md, c.w, x, qd, qd_dot, dq, dv, central != 0, fd_step, T);
    }
    return 0;
  });
}

// RK4 through one segment (hybrid.py: _integrate's inner loop).  nodes (m,), qd_nodes (m, n), qd_mid (m-1, n);
// xr_nodes (m, nx) and xr_mid (m-1, nx) may be null (no cost), Q (nx) the cost's weights.  Fills X and F
// (m, nx) and adds the segment's cost to *J; Jsteps (m - 1, may be null) receives each step's share, the terms
// *J sums in order.  Returns 0, 1 when the state became non-finite, -1 on error.
int fl_simulate(void* hp, const double* mode, long m, const double* nodes, const double* qd_nodes,
                const double* qd_mid, const double* x0, const double* xr_nodes, const double* xr_mid,
                const double* Q, double* X, double* F, double* J, double* Jsteps) {
  return guarded([&] {
    Call c(hp, mode);
    const Robot& r = c.r;
    const int n = c.n, nx = c.nx;
    const Mode& md = c.md;
    Work& w = c.w;
    MapR Xm(X, m, nx), Fm(F, m, nx);
    Vec x = CMapV(x0, nx), k1(nx), k2(nx), k3(nx), k4(nx);
    auto field = [&](const Vec& s, const double* qd, Vec& out) {
      accel(r, md, w, s.head(n), s.tail(n), qd);
      out.head(n) = s.tail(n);
      out.tail(n) = w.a;
    };
    const bool cost = xr_nodes != nullptr;
    const CMapV Qv(Q, nx);
    double Jsum = 0.0;
    Xm.row(0) = x.transpose();
    for (long k = 0; k + 1 < m; ++k) {
      const double hk = nodes[k + 1] - nodes[k];
      const double* qm = qd_mid + k * n;
      field(x, qd_nodes + k * n, k1);
      const Vec x2 = x + 0.5 * hk * k1;
      field(x2, qm, k2);
      const Vec x3 = x + 0.5 * hk * k2;
      field(x3, qm, k3);
      const Vec x4 = x + hk * k3;
      field(x4, qd_nodes + (k + 1) * n, k4);
      if (cost) {
        const CMapV r1(xr_nodes + k * nx, nx), rm(xr_mid + k * nx, nx), r4(xr_nodes + (k + 1) * nx, nx);
        const Vec e1 = x - r1, e2 = x2 - rm, e3 = x3 - rm, e4 = x4 - r4;
        const double jk = hk / 12.0 * (Qv.dot(e1.cwiseAbs2()) + 2 * Qv.dot(e2.cwiseAbs2()) +
                                       2 * Qv.dot(e3.cwiseAbs2()) + Qv.dot(e4.cwiseAbs2()));
        Jsum += jk;
        if (Jsteps) Jsteps[k] = jk;
      }
      Fm.row(k) = k1.transpose();
      x += hk / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4);
      Xm.row(k + 1) = x.transpose();
      if (!x.allFinite()) return 1;
    }
    field(x, qd_nodes + (m - 1) * n, k1);
    Fm.row(m - 1) = k1.transpose();
    *J += Jsum;
    return (std::isfinite(Jsum) && k1.allFinite()) ? 0 : 1;
  });
}

// D1f and D2f at `count` states X (count, nx) with their desired q and qdot; optionally D1^2a (count, n, nx, nx).
// Runs on `threads` threads, each with its own Pinocchio Data (adjoints.py: _segment_linearizations).
int fl_linearize(void* hp, const double* mode, long count, const double* X, const double* qd, const double* qd_dot,
                 double* A, double* ft, double* T, int central, double fd_step, int threads) {
  return guarded([&] {
    Call c(hp, mode);
    Handle* h = c.h;
    const Robot& r = c.r;
    const int n = c.n, nx = c.nx;
    const Mode& md = c.md;
    for (int t = 0; t < threads; ++t) work(h, t);  // allocate before the threads start
    parallel_for(static_cast<int>(count), threads, [&](int t, int lo, int hi) {
      Work& w = h->works[t];
      Mat dq(n, n), dv(n, n);
      Vec dt(n);
      for (int k = lo; k < hi; ++k) {
        const size_t kk = static_cast<size_t>(k);
        linearize_point(r, md, w, X + kk * nx, qd + kk * n, qd_dot + kk * n, A + kk * nx * nx,
                        ft ? ft + kk * nx : nullptr, dq, dv, dt);
        if (T)
          second_derivative(r, md, w, X + kk * nx, qd + kk * n, qd_dot + kk * n, dq, dv, central != 0, fd_step,
                            T + kk * n * nx * nx);
      }
    });
    return 0;
  });
}

// Backward RK4 sweep of psi (eq. 6) and, when T_nodes is not null, Omega (eq. 16) through one segment, for the
// quadratic cost with weights Q.  psi (nx) and Om (nx, nx) are updated in place from the segment's end to its
// start (adjoints.py: sensitivities' backward loop).
int fl_backward(long m, int nx, const double* h, const double* A_nodes, const double* A_mid, const double* T_nodes,
                const double* T_mid, const double* e_nodes, const double* e_mid, const double* Q, double* psi,
                double* Om) {
  return guarded([&] {
    const int n = nx / 2;
    const bool hess = T_nodes != nullptr;
    const CMapV Qv(Q, nx);
    MapV p(psi, nx);
    MapR O(Om, nx, nx);
    Vec pv = p, k1(nx), k2(nx), k3(nx), k4(nx), ps(nx);
    Mat Ov = O, K1(nx, nx), K2(nx, nx), K3(nx, nx), K4(nx, nx), Os(nx, nx), L(nx, nx);
    const size_t sa = static_cast<size_t>(nx) * nx, st = static_cast<size_t>(n) * nx * nx;
    auto g_psi = [&](const Vec& pp, const double* A, const double* e, Vec& out) {
      out = -Qv.cwiseProduct(CMapV(e, nx)) - CMapR(A, nx, nx).transpose() * pp;
    };
    auto g_Om = [&](const Vec& pp, const Mat& OO, const double* A, const double* T, Mat& out) {
      const CMapR Am(A, nx, nx);
      L.setZero();
      for (int j = 0; j < n; ++j) L += pp[n + j] * CMapR(T + j * sa, nx, nx);
      out = -L - Am.transpose() * OO - OO * Am;
      out.diagonal() -= Qv;
    };
    for (long k = m - 2; k >= 0; --k) {
      const double hk = h[k];
      const double *An = A_nodes + (k + 1) * sa, *Am = A_mid + k * sa, *A0 = A_nodes + k * sa;
      const double *en = e_nodes + (k + 1) * nx, *em = e_mid + k * nx, *e0 = e_nodes + k * nx;
      g_psi(pv, An, en, k1);
      if (hess) g_Om(pv, Ov, An, T_nodes + (k + 1) * st, K1);
      ps = pv - 0.5 * hk * k1;
      g_psi(ps, Am, em, k2);
      if (hess) {
        Os = Ov - 0.5 * hk * K1;
        g_Om(ps, Os, Am, T_mid + k * st, K2);
      }
      ps = pv - 0.5 * hk * k2;
      g_psi(ps, Am, em, k3);
      if (hess) {
        Os = Ov - 0.5 * hk * K2;
        g_Om(ps, Os, Am, T_mid + k * st, K3);
      }
      ps = pv - hk * k3;
      g_psi(ps, A0, e0, k4);
      if (hess) {
        Os = Ov - hk * K3;
        g_Om(ps, Os, A0, T_nodes + k * st, K4);
        Ov -= hk / 6.0 * (K1 + 2 * K2 + 2 * K3 + K4);
      }
      pv -= hk / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4);
    }
    p = pv;
    if (hess) O = Ov;
    return 0;
  });
}

// State transition over one segment by forward RK4 on the linearization (adjoints.py: segment_transition).
int fl_transition(long m, int nx, const double* h, const double* A_nodes, const double* A_mid, double* Phi) {
  return guarded([&] {
    const size_t sa = static_cast<size_t>(nx) * nx;
    Mat P = Mat::Identity(nx, nx), K1(nx, nx), K2(nx, nx), K3(nx, nx), K4(nx, nx);
    for (long j = 0; j + 1 < m; ++j) {
      const double hj = h[j];
      const CMapR A0(A_nodes + j * sa, nx, nx), Am(A_mid + j * sa, nx, nx), A1(A_nodes + (j + 1) * sa, nx, nx);
      K1.noalias() = A0 * P;
      K2.noalias() = Am * (P + 0.5 * hj * K1);
      K3.noalias() = Am * (P + 0.5 * hj * K2);
      K4.noalias() = A1 * (P + hj * K3);
      P += hj / 6.0 * (K1 + 2 * K2 + 2 * K3 + K4);
    }
    MapR(Phi, nx, nx) = P;
    return 0;
  });
}

}  // extern "C"
