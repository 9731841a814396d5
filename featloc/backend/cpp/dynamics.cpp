// featloc native kernels: the mode vector field f (dynamics.py: ModeDynamics._solve, FlightDynamics._solve), one
// segment's RK4 (hybrid.py: _integrate's inner loop), the linearizations D1f, D2f and D1^2f (dynamics.py:
// _accel_jacobians, second_derivative) and the threaded sweep over a segment's states (adjoints.py:
// _segment_linearizations).  Every Pinocchio algorithm is called with the argument types that libpinocchio is
// instantiated for (PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION), so none of them is compiled here.
#include "robot.hpp"

#include <pinocchio/algorithm/aba-derivatives.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics-derivatives.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea-derivatives.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#include <algorithm>
#include <cmath>
#include <exception>
#include <thread>
#include <vector>

namespace featloc_native {

namespace {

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

// The tip's Jacobian (into w.J), velocity and classical-acceleration drift, read from a kinematics pass at zero
// acceleration that left w.data's placements, joint Jacobians, velocities and accelerations.
void tip_quantities(const Robot& r, Work& w, Vec3& vel, Vec3& gamma) {
  w.J6.setZero();
  pinocchio::getFrameJacobian(r.model, w.data, r.fid, LWA, w.J6);
  w.J = w.J6.topRows<3>();
  vel = pinocchio::getFrameVelocity(r.model, w.data, r.fid, LWA).linear();
  gamma = pinocchio::getFrameClassicalAcceleration(r.model, w.data, r.fid, LWA).linear();
}

// Tip Jacobian, velocity and classical-acceleration drift at (q, v) (dynamics.py: _solve's first lines), from one
// kinematics pass: the joint Jacobians reuse its placements.
void tip_kinematics(const Robot& r, Work& w, const Vec& q, const Vec& v, Vec3& vel, Vec3& gamma) {
  pinocchio::forwardKinematics(r.model, w.data, q, v, w.zero);
  pinocchio::computeJointJacobians(r.model, w.data);
  tip_quantities(r, w, vel, gamma);
}

// M(q)^-1 through the Cholesky factor of CRBA's M (n is small: the solves cost less than a second ABA).
void mass_factor(const Robot& r, Work& w, const Vec& q) {
  w.Minv = pinocchio::crba(r.model, w.data, CRef(q));
  symmetrize_upper(w.Minv);
  w.llt.compute(w.Minv);
}

// The KKT solution (a, lambda) given tau, h, the tip kinematics and M's factor; fills w.Jn, w.a0, w.b, w.a.
// In place in w's buffers: the kernels call it at every RK4 stage, where a heap allocation costs as much as
// an Eigen product on these sizes.
double kkt(const Mode& md, Work& w, const Vec& h, const Vec3& vel, const Vec3& gamma, double s) {
  const Vec3 wd = md.nrm - md.mu * s * md.t;
  w.Jn.noalias() = w.J.transpose() * md.nrm;
  w.a0 = w.tau - h;
  w.llt.solveInPlace(w.a0);
  w.b.noalias() = w.J.transpose() * wd;
  w.llt.solveInPlace(w.b);
  w.denom = w.Jn.dot(w.b);
  const double lam = -(md.nrm.dot(gamma) + md.beta * md.nrm.dot(vel) + w.Jn.dot(w.a0)) / w.denom;
  w.a = w.a0 + lam * w.b;
  return lam;
}

// f's acceleration a(q, v, t) (dynamics.py: ModeDynamics._solve, FlightDynamics._solve).
void accel(const Robot& r, const Mode& md, Work& w, const Vec& q, const Vec& v, const double* qd) {
  controller_torque(r, md, w, q, v, qd);
  if (!md.contact) {
    if (md.gravity) w.tau += pinocchio::computeGeneralizedGravity(r.model, w.data, q);
    w.a = pinocchio::aba(r.model, w.data, CRef(q), CRef(v), CRef(w.tau));
    return;
  }
  Vec3 vel, gamma;
  tip_kinematics(r, w, q, v, vel, gamma);
  mass_factor(r, w, q);
  const Vec& h = bias(r, md, w, q, v);
  kkt(md, w, h, vel, gamma, std::tanh(md.t.dot(vel) / md.eps));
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

}  // namespace

// Which way of forming d(J e_j)/dq this robot uses: the one-pass Hessian form in the index order that matches
// the pass-per-joint reference at a few configurations (0 or 1), else the reference itself (2).
int choose_hessian_form(Robot& r, Work& w) {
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

namespace {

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
    w.a = pinocchio::aba(r.model, w.data, CRef(q), CRef(v), CRef(w.tau));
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
  // One kinematics-derivative pass at zero acceleration gives the tip's Jacobian, velocity and acceleration
  // drift gamma, and their derivatives.  The classical acceleration J a + gamma is linear in a, so its
  // derivative in q at a is gamma's plus sum_j a_j d(J e_j)/dq (from configuration_terms) and its derivative in
  // v is gamma's: the pass need not wait for a, and the KKT solve reads it too (a kinematics pass fewer).
  const auto& frame = r.model.frames[r.fid];
  pinocchio::computeForwardKinematicsDerivatives(r.model, w.data, q, v, w.zero);
  Vec3 vel, gamma;
  tip_quantities(r, w, vel, gamma);
  w.v_dq.setZero(); w.a_dq.setZero(); w.a_dv.setZero(); w.a_da.setZero();
  pinocchio::getPointClassicAccelerationDerivatives(r.model, w.data, frame.parentJoint, frame.placement, LWA,
                                                    w.v_dq, w.a_dq, w.a_dv, w.a_da);
  const double s = std::tanh(md.t.dot(vel) / md.eps);
  const Vec3 wd = md.nrm - md.mu * s * md.t;
  const double lam = kkt(md, w, bias(r, md, w, q, v), vel, gamma, s);
  for (int j = 0; j < n; ++j) w.a_dq += w.a[j] * w.dJ[j];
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
  for (int j = 0; j < n; ++j) w.dJTw.row(j) = wd.transpose() * w.dJ[j];  // d(J^T w)/dq at fixed w
  // friction direction varies with the tangential velocity: dw = -mu s'(v_t) dv_t t, with dv_t/dv = J^T t
  const double ds = (1.0 - s * s) / md.eps;
  w.dvt_dq.noalias() = w.v_dq.transpose() * md.t;
  w.JTt.noalias() = w.J.transpose() * md.t;
  const double coef = lam * md.mu * ds;
  w.dR_dq -= lam * w.dJTw;
  for (int k = 0; k < n; ++k) {  // the rank-one terms column by column: no temporary
    w.dR_dq.col(k) += (coef * w.dvt_dq[k]) * w.JTt;
    w.dR_dv.col(k) += (coef * w.JTt[k]) * w.JTt;
  }
  // constraint row c = n.(J a + gamma) + beta n.(J v); implicit differentiation by the Schur complement
  w.R.leftCols(n) = w.dR_dq;
  w.R.middleCols(n, n) = w.dR_dv;
  w.R.col(2 * n) = -md.kp.cwiseProduct(qdd);
  w.dc.head(n).noalias() = w.a_dq.transpose() * md.nrm;
  w.dc.head(n).noalias() += md.beta * (w.v_dq.transpose() * md.nrm);
  w.dc.segment(n, n).noalias() = w.a_dv.transpose() * md.nrm;
  w.dc.segment(n, n) += md.beta * w.Jn;  // J^T n
  w.dc[2 * n] = 0.0;
  w.MinvR.noalias() = w.Minv * w.R;
  w.coefs.noalias() = w.Jn.transpose() * w.MinvR;
  w.coefs -= w.dc.transpose();
  w.coefs /= w.denom;
  w.sol = -w.MinvR;
  w.sol.noalias() += w.b * w.coefs;
  da_dq = w.sol.leftCols(n);
  da_dv = w.sol.middleCols(n, n);
  da_dt = w.sol.col(2 * n);
}

// A = D1f (nx, nx), ft = D2f (nx) into row-major buffers.
void linearize_point(const Robot& r, const Mode& md, Work& w, const double* x, const double* qd,
                     const double* qd_dot, double* A, double* ft, Mat& dq, Mat& dv, Vec& dt) {
  const int n = r.n, nx = 2 * n;
  w.q = CMapV(x, n);
  w.v = CMapV(x + n, n);
  accel_jacobians(r, md, w, w.q, w.v, qd, qd_dot, dq, dv, dt);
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
    w.q = xp.head(n);
    w.v = xp.tail(n);
    accel_jacobians(r, md, w, w.q, w.v, qd, qd_dot, dqp, dvp, dt, reuse);
    if (central) {
      xp[k] = x[k] - hk;
      w.q = xp.head(n);
      w.v = xp.tail(n);
      accel_jacobians(r, md, w, w.q, w.v, qd, qd_dot, dqm, dvm, dt, reuse);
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

}  // namespace

}  // namespace featloc_native

using namespace featloc_native;

// One mode's acceleration and its Jacobians at a single state (tests; the Python path's counterpart).
FL_API int fl_point(void* hp, const double* mode, const double* x, const double* qd, const double* qd_dot,
                    double* f, double* A, double* ft, double* T, int central, double fd_step) {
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
FL_API int fl_simulate(void* hp, const double* mode, long m, const double* nodes, const double* qd_nodes,
                       const double* qd_mid, const double* x0, const double* xr_nodes, const double* xr_mid,
                       const double* Q, double* X, double* F, double* J, double* Jsteps) {
  return guarded([&] {
    Call c(hp, mode);
    const Robot& r = c.r;
    const int n = c.n, nx = c.nx;
    const Mode& md = c.md;
    Work& w = c.w;
    MapR Xm(X, m, nx), Fm(F, m, nx);
    Vec x = CMapV(x0, nx), k1(nx), k2(nx), k3(nx), k4(nx), x2(nx), x3(nx), x4(nx);
    auto field = [&](const Vec& s, const double* qd, Vec& out) {
      w.q = s.head(n);
      w.v = s.tail(n);
      accel(r, md, w, w.q, w.v, qd);
      out.head(n) = w.v;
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
      x2 = x + 0.5 * hk * k1;
      field(x2, qm, k2);
      x3 = x + 0.5 * hk * k2;
      field(x3, qm, k3);
      x4 = x + hk * k3;
      field(x4, qd_nodes + (k + 1) * n, k4);
      if (cost) {
        const CMapV r1(xr_nodes + k * nx, nx), rm(xr_mid + k * nx, nx), r4(xr_nodes + (k + 1) * nx, nx);
        const double jk = hk / 12.0 * (Qv.dot((x - r1).cwiseAbs2()) + 2 * Qv.dot((x2 - rm).cwiseAbs2()) +
                                       2 * Qv.dot((x3 - rm).cwiseAbs2()) + Qv.dot((x4 - r4).cwiseAbs2()));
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
FL_API int fl_linearize(void* hp, const double* mode, long count, const double* X, const double* qd,
                        const double* qd_dot, double* A, double* ft, double* T, int central, double fd_step,
                        int threads) {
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
