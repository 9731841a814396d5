// featloc native kernels: loading a robot (its model from Pinocchio's serialized string, the gravity-free copy, the
// Hessian form) and the per-thread buffers.  Boost.Serialization instantiates a reader for every joint type here,
// which is most of this file's compile time and none of the run time (once per robot), so _native.py compiles this
// file with less optimization (-O1) than the kernels.
#include "robot.hpp"

#if __has_include(<pinocchio/serialization/model.hpp>)  // Pinocchio 3
#include <pinocchio/serialization/model.hpp>
#else  // Pinocchio 4: one header for all serialization
#include <pinocchio/serialization.hpp>
#endif

#include <stdexcept>

namespace featloc_native {

thread_local std::string g_error;

Work::Work(const Robot& r)
    : data(r.model), data_ng(r.model_ng), zero(Vec::Zero(r.n)), tau(r.n), a0(r.n), b(r.n), a(r.n),
      J6(6, r.n), J(3, r.n), v_dq(3, r.n), a_dq(3, r.n), a_dv(3, r.n), a_da(3, r.n),
      dJv(3, r.n), Minv(r.n, r.n), dR_dq(r.n, r.n), dR_dv(r.n, r.n), dJTw(r.n, r.n),
      R(r.n, 2 * r.n + 1), MinvR(r.n, 2 * r.n + 1), sol(r.n, 2 * r.n + 1), G(r.n, r.n), dc(2 * r.n + 1),
      ej(Vec::Zero(r.n)), dJ(r.n, Eigen::Matrix<double, 3, Eigen::Dynamic>(3, r.n)), llt(r.n), H(6, r.n, r.n),
      Jp(3, r.n), q(r.n), v(r.n), Jn(r.n), dvt_dq(r.n), JTt(r.n), coefs(2 * r.n + 1) {}

Work& work(Handle* h, int t) {
  while (static_cast<int>(h->works.size()) <= t) h->works.emplace_back(h->robot);
  return h->works[t];
}

}  // namespace featloc_native

using namespace featloc_native;

FL_API const char* fl_last_error() { return g_error.c_str(); }

FL_API void* fl_robot_new(const char* serialized, long tip_frame_id) {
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
    {
      Work scratch(h->robot);
      h->robot.hessian = choose_hessian_form(h->robot, scratch);
    }
    work(h, 0);
    return 0;
  });
  if (rc != 0) {
    delete h;
    return nullptr;
  }
  return h;
}

FL_API void fl_robot_free(void* h) { delete static_cast<Handle*>(h); }

FL_API long fl_robot_nv(void* h) { return static_cast<Handle*>(h)->robot.n; }

// 0/1: d(J e_j)/dq from the kinematic Hessian (in one index order or the other), 2: one pass per joint.
FL_API long fl_robot_hessian_form(void* h) { return static_cast<Handle*>(h)->robot.hessian; }
