/* The embedded step as one translation unit: the generated controller, the operators and
 * the scenario's constants are compiled together, so the operators' kind dispatch folds
 * away, their loops run over known sizes and the controller's arguments are known
 * pointers (what link-time optimisation would give, with -fstack-usage still available). */
#include "fj_controller.c"
#include "fje_trig.c"
#define FJ_COS fje_cos
#define FJ_SIN fje_sin
#include "fj_operator.c"
#include "fje_params.c"
#include "fje_step.c"
