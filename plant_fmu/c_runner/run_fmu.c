/* Run the Puma560Contact FMU binary without Python: proof that it is self-contained.
 *
 * Usage: run_fmu <path to Puma560Contact.so> <GUID> <n_steps> [tau2_nm]
 * dlopens the shared object, instantiates it, holds q = 0 with a constant joint-2 torque
 * (default 0 = free fall), steps n_steps x 1 ms and prints "t q1..q6 ns_per_step" on stdout.
 * Exit code 0 on success, 1 on any FMI error. Built and run by tests/test_fmu_selfcontained.py.
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
  (void)env;
  va_list ap;
  va_start(ap, message);
  fprintf(stderr, "[%s|%d|%s] ", name, (int)status, category);
  vfprintf(stderr, message, ap);
  fprintf(stderr, "\n");
  va_end(ap);
}

#define LOAD(var, type, sym)                                  \
  type var = (type)dlsym(lib, sym);                           \
  if (!var) {                                                 \
    fprintf(stderr, "missing symbol %s\n", sym);              \
    return 1;                                                 \
  }

int main(int argc, char** argv) {
  if (argc < 4) {
    fprintf(stderr, "usage: %s lib.so guid n_steps [tau2]\n", argv[0]);
    return 2;
  }
  void* lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
  if (!lib) {
    fprintf(stderr, "dlopen: %s\n", dlerror());
    return 1;
  }
  LOAD(inst, fmi2InstantiateTYPE*, "fmi2Instantiate");
  LOAD(setup, fmi2SetupExperimentTYPE*, "fmi2SetupExperiment");
  LOAD(enter, fmi2EnterInitializationModeTYPE*, "fmi2EnterInitializationMode");
  LOAD(exit_, fmi2ExitInitializationModeTYPE*, "fmi2ExitInitializationMode");
  LOAD(set_real, fmi2SetRealTYPE*, "fmi2SetReal");
  LOAD(get_real, fmi2GetRealTYPE*, "fmi2GetReal");
  LOAD(do_step, fmi2DoStepTYPE*, "fmi2DoStep");
  LOAD(free_inst, fmi2FreeInstanceTYPE*, "fmi2FreeInstance");

  fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
  fmi2Component c = inst("c_runner", fmi2CoSimulation, argv[2], "", &cb, fmi2False, fmi2False);
  if (!c) return 1;
  if (setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) > fmi2Warning) return 1;
  if (enter(c) > fmi2Warning || exit_(c) > fmi2Warning) return 1;
  const long n = atol(argv[3]);
  const double tau2 = argc > 4 ? atof(argv[4]) : 0.0;
  const fmi2ValueReference vr_tau[6] = {0, 1, 2, 3, 4, 5};
  const double tau[6] = {0.0, tau2, 0.0, 0.0, 0.0, 0.0};
  /* Value references of q_1..q_6 are passed as argv[5] (first VR) when given; default 41. */
  const unsigned vr_q0 = argc > 5 ? (unsigned)atol(argv[5]) : 41u;
  fmi2ValueReference vr_q[6];
  for (int k = 0; k < 6; ++k) vr_q[k] = vr_q0 + (unsigned)k;
  double q[6];
  struct timespec t0, t1;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  double t = 0.0;
  for (long i = 0; i < n; ++i) {
    if (set_real(c, vr_tau, 6, tau) > fmi2Warning) return 1;
    if (do_step(c, t, 1e-3, fmi2True) > fmi2Warning) return 1;
    t += 1e-3;
  }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  if (get_real(c, vr_q, 6, q) > fmi2Warning) return 1;
  const double ns = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) /
                    (double)(n > 0 ? n : 1);
  printf("%.6f %.17g %.17g %.17g %.17g %.17g %.17g %.0f\n", t, q[0], q[1], q[2], q[3], q[4], q[5], ns);
  free_inst(c);
  dlclose(lib);
  return 0;
}
