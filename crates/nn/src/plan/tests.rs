//! Plans against their operators run by hand in both layouts, and the plans and inputs refused.

use super::*;

/// Seeded values in [-1, 1).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn conv(seed: u64) -> Arc<PaddedConv> {
    let (k, c) = (3, 8);
    let w = values(c * c * k * k, seed);
    let b = values(c, seed + 1);
    Arc::new(PaddedConv::new(k, c, c, 1, false, &w, &b, None).unwrap())
}

fn step(op: Op, activation: Activation, inputs: &[usize], output: usize) -> Step {
    Step {
        op,
        activation,
        inputs: inputs.to_vec(),
        output,
        input_shapes: vec![[6, 5, 8]; inputs.len()],
        output_shape: [6, 5, 8],
        node: format!("step{output}"),
    }
}

#[test]
fn a_plan_gives_its_operators_run_by_hand_across_both_layouts() {
    // Expect: padded convolutions (one with an activation that moves 0, so its output is
    // copied out; one whose ReLU runs on the padded buffer), a residual sum of a pixel
    // slot and a padded one, and a flat operator on a padded image give, bit for bit,
    // the same operators called directly; an output also read by later steps survives.
    let (a, b) = (conv(3), conv(5));
    let padded = |conv: &Arc<PaddedConv>| Op::Padded {
        conv: Arc::clone(conv),
        size: [6, 5],
    };
    let steps = vec![
        step(padded(&a), Activation::Sigmoid, &[0], 1),
        step(padded(&b), Activation::Relu, &[1], 2),
        step(Op::AddRelu, Activation::Identity, &[2, 1], 3),
        step(
            Op::BinaryConstant {
                op: Binary::Mul,
                constant: vec![2.0],
                b_first: false,
            },
            Activation::Identity,
            &[3],
            4,
        ),
    ];
    let plan = Plan::new([6, 5, 8], steps, 5, &[4, 1]).unwrap();
    assert_eq!(plan.frees[2], vec![2]);
    let ws = Workspace::new(pvmap_core::cpu::isa());
    let pool = BufferPool::new(8);
    let x = values(6 * 5 * 8, 9);
    let out = plan
        .run(Value::Pixels(x.clone()), &pool, &ws, None)
        .unwrap();
    let got: Vec<Vec<f32>> = out.into_iter().map(|v| v.into_pixels(&pool)).collect();

    let shape = [6, 5, 8];
    let image = Image::from_pixels(&ws, &x, shape, 1).unwrap();
    let mut y1 = a.forward(&image).unwrap().to_pixels(Vec::new());
    y1.iter_mut()
        .for_each(|v| *v = Activation::Sigmoid.apply(*v));
    let y1_padded = Image::from_pixels(&ws, &y1, shape, 1).unwrap();
    let y2 = b.forward(&y1_padded).unwrap().to_pixels(Vec::new());
    let y3: Vec<f32> = y2
        .iter()
        .zip(&y1)
        .map(|(p, q)| (p.max(0.0) + q).max(0.0))
        .collect();
    let y4: Vec<f32> = y3.iter().map(|v| v * 2.0).collect();
    assert_eq!(got, vec![y4, y1]);
}

#[test]
fn miswired_plans_are_refused() {
    // Expect: reading a slot nothing wrote, reading a slot as another shape, writing the
    // input's slot, and an output nothing writes are each an error naming the step.
    let act = Activation::Identity;
    let unwritten = Plan::new([6, 5, 8], vec![step(Op::Activation, act, &[2], 1)], 3, &[1]);
    assert!(unwritten
        .unwrap_err()
        .to_string()
        .contains("before it is written"));
    let mut wrong = step(Op::Activation, act, &[0], 1);
    wrong.input_shapes = vec![[6, 5, 4]];
    let err = Plan::new([6, 5, 8], vec![wrong], 2, &[1]).unwrap_err();
    assert!(err.to_string().contains("holds [6, 5, 8]"), "{err}");
    let input = Plan::new([6, 5, 8], vec![step(Op::Activation, act, &[0], 0)], 1, &[0]);
    assert!(input.unwrap_err().to_string().starts_with("step0"));
    let missing = Plan::new([6, 5, 8], vec![step(Op::Activation, act, &[0], 1)], 3, &[2]);
    assert!(missing.unwrap_err().to_string().contains("never written"));
}

#[test]
fn an_input_of_the_wrong_size_is_an_error() {
    // Expect: the executor refuses an input whose length is not the plan's h·w·c.
    let plan = Plan::new(
        [6, 5, 8],
        vec![step(Op::Activation, Activation::Relu, &[0], 1)],
        2,
        &[1],
    )
    .unwrap();
    let ws = Workspace::new(pvmap_core::cpu::isa());
    let err = plan
        .run(Value::Pixels(vec![0.0; 7]), &BufferPool::new(2), &ws, None)
        .unwrap_err();
    assert!(err.to_string().contains("got 7 values"), "{err}");
}
