// featloc native kernels: the backward psi/Omega sweep and the state transition Phi over one segment
// (adjoints.py), on Eigen alone.
#include "common.hpp"

using namespace featloc_native;

// Backward RK4 sweep of psi (eq. 6) and, when T_nodes is not null, Omega (eq. 16) through one segment, for the
// quadratic cost with weights Q.  psi (nx) and Om (nx, nx) are updated in place from the segment's end to its
// start (adjoints.py: sensitivities' backward loop).
FL_API int fl_backward(long m, int nx, const double* h, const double* A_nodes, const double* A_mid,
                       const double* T_nodes, const double* T_mid, const double* e_nodes, const double* e_mid,
                       const double* Q, double* psi, double* Om, int omega) {
  return guarded([&] {
    const int n = nx / 2;
    // omega without T: the Gauss-Newton Omega, whose sweep leaves out psi . D1^2 f (adjoints.py)
    const bool hess = omega != 0, curvature = T_nodes != nullptr;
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
      if (curvature)
        for (int j = 0; j < n; ++j) L += pp[n + j] * CMapR(T + j * sa, nx, nx);
      out = -L - Am.transpose() * OO - OO * Am;
      out.diagonal() -= Qv;
    };
    for (long k = m - 2; k >= 0; --k) {
      const double hk = h[k];
      const double *An = A_nodes + (k + 1) * sa, *Am = A_mid + k * sa, *A0 = A_nodes + k * sa;
      const double *en = e_nodes + (k + 1) * nx, *em = e_mid + k * nx, *e0 = e_nodes + k * nx;
      g_psi(pv, An, en, k1);
      if (hess) g_Om(pv, Ov, An, curvature ? T_nodes + (k + 1) * st : nullptr, K1);
      ps = pv - 0.5 * hk * k1;
      g_psi(ps, Am, em, k2);
      if (hess) {
        Os = Ov - 0.5 * hk * K1;
        g_Om(ps, Os, Am, curvature ? T_mid + k * st : nullptr, K2);
      }
      ps = pv - 0.5 * hk * k2;
      g_psi(ps, Am, em, k3);
      if (hess) {
        Os = Ov - 0.5 * hk * K2;
        g_Om(ps, Os, Am, curvature ? T_mid + k * st : nullptr, K3);
      }
      ps = pv - hk * k3;
      g_psi(ps, A0, e0, k4);
      if (hess) {
        Os = Ov - hk * K3;
        g_Om(ps, Os, A0, curvature ? T_nodes + k * st : nullptr, K4);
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
FL_API int fl_transition(long m, int nx, const double* h, const double* A_nodes, const double* A_mid,
                         double* Phi) {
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

